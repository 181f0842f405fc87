"""Public API: ``permqn.memory`` is :mod:`permqn.paper.memory`, re-exported under its documented name."""

from permqn.paper.memory import *  # noqa: F401,F403
from permqn.paper.memory import __all__  # noqa: F401
