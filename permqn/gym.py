"""Public API: importing ``permqn.gym`` registers the Gymnasium env ``permqn/Coverage-v0``
(:mod:`permqn.envs.gym`, re-exported under its documented name)."""

from permqn.envs.gym import *  # noqa: F401,F403
from permqn.envs.gym import __all__  # noqa: F401
