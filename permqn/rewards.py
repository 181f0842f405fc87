"""Public API: ``permqn.rewards`` is :mod:`permqn.paper.rewards`, re-exported under its documented name."""

from permqn.paper.rewards import *  # noqa: F401,F403
from permqn.paper.rewards import __all__  # noqa: F401
