"""Cell codes, actions and the move table: the one place the world's vocabulary is defined.

Cell codes (used by the known map, the baselines, the planners and the plots):

========  =====  ===========================================
name      code   meaning
========  =====  ===========================================
UNKNOWN   0      never sensed
FREE      1      known free, not yet visited
OBSTACLE  2      known obstacle (bumped, sensed, or off-map)
VISITED   3      visited by the robot (known free)
========  =====  ===========================================

Actions: the paper's four moves (:data:`MOVES`, also the 4-neighbour offsets every planner and view
uses) and, with the missions' dock option (:mod:`permqn.world.missions`), ``DOCK = 4``, which does not
move; :data:`ACTION_DELTAS` is the step's displacement table over all of them (the dock's row is
``(0, 0)``).
"""

from __future__ import annotations

import torch

UNKNOWN, FREE, OBSTACLE, VISITED = 0, 1, 2, 3
CELL_CODES = {"unknown": UNKNOWN, "free": FREE, "obstacle": OBSTACLE, "visited": VISITED}

#: Actions in the paper's order: 0 = up (forward), 1 = down (backward), 2 = left, 3 = right; then
#: 4 = dock (only in a mission env with ``dock``: the action space is the first 4 or all 5).
ACTION_NAMES = ("up", "down", "left", "right", "dock")
N_ACTIONS = len(ACTION_NAMES)
#: The paper's move actions (the action space without the dock).
N_MOVES = 4
DOCK = 4

#: The 4-neighbour offsets ``(row, col)`` in action order (also the planners' expansion order).
NEIGHBOUR_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))

#: Move action -> ``(row, col)`` displacement, ``[N_MOVES, 2]`` long (the 4-neighbour offsets).
MOVES = torch.tensor(NEIGHBOUR_OFFSETS, dtype=torch.long)

#: Every action -> ``(row, col)`` displacement, ``[N_ACTIONS, 2]`` long: the moves, and ``(0, 0)``
#: for the dock.
ACTION_DELTAS = torch.tensor(NEIGHBOUR_OFFSETS + ((0, 0),), dtype=torch.long)

#: Bit of each 4-neighbour in a packed neighbour mask (action order).
NEIGHBOUR_BITS = (1, 2, 4, 8)


def neighbours(pos: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The 4-neighbours of positions ``[B, 2]``: clamped rows and columns ``[B, 4]`` and an in-map mask."""
    off = MOVES.to(pos.device)
    nb = pos[:, None, :] + off[None]
    inside = (nb[..., 0] >= 0) & (nb[..., 0] < height) & (nb[..., 1] >= 0) & (nb[..., 1] < width)
    return nb[..., 0].clamp(0, height - 1), nb[..., 1].clamp(0, width - 1), inside
