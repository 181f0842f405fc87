"""``python train.py ...`` from a checkout: the same as the ``permqn-train`` command
(:mod:`permqn.cli.train`)."""

from permqn.cli.train import run

if __name__ == "__main__":
    run()
