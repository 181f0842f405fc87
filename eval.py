"""``python eval.py ...`` from a checkout: the same as the ``permqn-eval`` command
(:mod:`permqn.cli.eval`)."""

from permqn.cli.eval import run

if __name__ == "__main__":
    run()
