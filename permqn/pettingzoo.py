"""Public API: ``permqn.pettingzoo.TeamParallelEnv``, one team of robots as a PettingZoo parallel env
(:mod:`permqn.envs.pettingzoo`, re-exported under its documented name)."""

from permqn.envs.pettingzoo import *  # noqa: F401,F403
from permqn.envs.pettingzoo import __all__  # noqa: F401
