"""The two commands, ``permqn-train`` (:mod:`~permqn.cli.train`) and ``permqn-eval``
(:mod:`~permqn.cli.eval`); ``train.py`` and ``eval.py`` at the repository root call the same."""
