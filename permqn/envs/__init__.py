"""The torchrl environment over the world (:class:`CoverageEnv`, :func:`make_env`), its Gymnasium
adapter (:mod:`~permqn.envs.gym`) and the collectors that step it (:mod:`~permqn.envs.collectors`)."""

from permqn.envs.coverage import CoverageEnv, make_env

__all__ = ["CoverageEnv", "make_env"]
