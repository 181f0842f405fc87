"""Public API: ``permqn.replay`` is :mod:`permqn.paper.replay`, re-exported under its documented name."""

from permqn.paper.replay import *  # noqa: F401,F403
from permqn.paper.replay import __all__  # noqa: F401
