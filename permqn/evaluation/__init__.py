"""Evaluation: greedy episodes on maps (:mod:`~permqn.evaluation.episodes`), the one definition of
every metric (:mod:`~permqn.evaluation.metrics`) and the figures (:mod:`~permqn.evaluation.plotting`)."""
