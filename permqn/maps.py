"""Public API: ``permqn.maps`` is :mod:`permqn.common.maps`, re-exported under its documented name."""

from permqn.common.maps import *  # noqa: F401,F403
from permqn.common.maps import __all__  # noqa: F401
