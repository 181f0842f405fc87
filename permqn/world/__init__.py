"""The coverage world: the core (:mod:`~permqn.world.core`) and the views built on it.

* :mod:`permqn.world.cells` -- cell codes, actions, the move table.
* :mod:`permqn.world.core` -- the batched state and ``step(action) -> events`` (no TensorDict).
* :mod:`permqn.world.components` -- bases and coverable masks (batched component labelling).
* :mod:`permqn.world.observation` -- the multi-scale uint8 observation, kept incrementally.
* :mod:`permqn.world.guide` -- the guide moves (the nearest target's shortest known path).
* :mod:`permqn.world.team` -- teams of robots on one map (shared knowledge, robot occupancy).

:class:`permqn.envs.coverage.CoverageEnv` is the torchrl glue over these.
"""

from permqn.world.cells import (ACTION_DELTAS, ACTION_NAMES, CELL_CODES, DOCK, FREE, MOVES, N_ACTIONS, N_MOVES,
                                OBSTACLE, UNKNOWN, VISITED)
from permqn.world.core import World
from permqn.world.events import Events, Outcome

__all__ = ["ACTION_DELTAS", "ACTION_NAMES", "CELL_CODES", "DOCK", "FREE", "MOVES", "N_ACTIONS", "N_MOVES",
           "OBSTACLE", "UNKNOWN", "VISITED",
           "Events", "Outcome", "World"]
