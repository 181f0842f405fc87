"""Classical coverage baselines (docs/spec.md#learners), as policies with the interface of learned ones.

Every baseline is a :class:`tensordict.nn.TensorDictModuleBase`: called on a step's TensorDict it
writes ``"action"`` (long, the env's batch shape) and returns the TensorDict. Baselines read only
what the robot has sensed, never ``env.true_map``:

* ``"known_map"`` (int8 ``[B, H, W]`` cell codes of :mod:`permqn.envs.coverage`: UNKNOWN, FREE = known free
  and unvisited, OBSTACLE, VISITED; the env must be built with ``include_known_map=True``, as
  :func:`permqn.evaluation.episodes.evaluate_maps` does),
* ``"position"``, ``"base"``, ``"energy"`` and ``"step_count"`` (0 marks a new episode, which clears
  a baseline's per-robot plan).

The policies:

* :class:`RandomPolicy` -- uniform actions from its own seeded generator.
* :class:`FrontierPolicy` -- walk the shortest path over cells not known to be obstacles to the
  nearest cell that is neither visited nor a known obstacle (unknown or known-free); replan on
  discovery.
* :class:`WarnsdorffPolicy` -- the frontier's planner with Warnsdorff's tie-break: of the open
  neighbours, take the one with the fewest open neighbours of its own (then the heading, then
  action order), so the robot finishes a corridor, a corner or a pocket before it leaves it.
* :class:`BoustrophedonPolicy` -- BA*-like: sweep with the fixed motion priority up, down, right,
  left (which traces columns up and down, shifting one column right at each end), and when no
  neighbour is open, backtrack along the shortest known path to the nearest open cell (the same
  planner as the frontier) and resume sweeping.
* ``SafeReturn`` -- wraps any policy and walks home (and docks) when the remaining energy only
  just covers the known shortest path to the base plus a margin: :class:`permqn.planners.safety.SafeReturn`,
  re-exported here.

All planning is one breadth-first search, :func:`permqn.world.search.shortest_path`, over the flattened known map
(Python over ``bytes``, stopping at the first target, so a 256x256 map plans in milliseconds). A
policy keeps the planned path per robot and replans only when it is no longer valid: the robot is
not where the plan expects, the next cell became a known obstacle (a bump), or the target got
visited or turned out to be an obstacle. The loop over the robots of a batch is plain Python: a
baseline is a policy, not the env step, and evaluation batches are a few episodes.

When nothing reachable is left to cover, the planners head for the base and stay there ("stay" =
bump into a known obstacle or the map edge; with none around the base, try an unknown neighbour,
else step out and come back). Every tie-break and default here is ours (the paper describes its
baselines only by name).
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.names import PLANNERS
from permqn.world.search import shortest_path
from permqn.world.cells import FREE, NEIGHBOUR_OFFSETS, OBSTACLE, UNKNOWN, VISITED

#: Action -> (row, col) offset, in the paper's order 0 up, 1 down, 2 left, 3 right.
DELTAS = NEIGHBOUR_OFFSETS
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3

#: Per cell code (index): may a path pass through it / end on it.
NOT_OBSTACLE = tuple(code != OBSTACLE for code in range(4))  # frontier paths: unknown allowed
KNOWN_FREE = tuple(code in (FREE, VISITED) for code in range(4))  # paths home: sensed free only
OPEN = tuple(code in (UNKNOWN, FREE) for code in range(4))  # cells still to cover

BASELINES = PLANNERS  # every planner make_baseline builds, by name


# ----------------------------------------------------------------------------------------------
# Moves on the flat known map (the planner is permqn.world.search.shortest_path)
# ----------------------------------------------------------------------------------------------


def step_action(cell: int, nxt: int, width: int) -> int:
    """The action moving from flat cell ``cell`` to its 4-neighbour ``nxt``."""
    dr = nxt // width - cell // width
    dc = nxt % width - cell % width
    return DELTAS.index((dr, dc))


def neighbour(cell: int, action: int, height: int, width: int) -> Optional[int]:
    """Flat index of the cell ``action`` leads to, or ``None`` off the map."""
    r, c = divmod(cell, width)
    dr, dc = DELTAS[action]
    r, c = r + dr, c + dc
    if 0 <= r < height and 0 <= c < width:
        return r * width + c
    return None


def stay_action(codes: bytes, height: int, width: int, cell: int) -> int:
    """An action that keeps the robot on ``cell``: a bump into the map edge or a known obstacle.

    With neither around, an unknown neighbour is tried (it may be an obstacle), else action 0
    (the robot steps out and the caller walks it back).
    """
    unknown = None
    for a in range(4):
        nb = neighbour(cell, a, height, width)
        if nb is None or codes[nb] == OBSTACLE:
            return a
        if unknown is None and codes[nb] == UNKNOWN:
            unknown = a
    return UP if unknown is None else unknown


class Plan:
    """A robot's cached path: cells still to walk (next cell last, for O(1) pops)."""

    __slots__ = ("cells", "home")

    def __init__(self) -> None:
        self.cells: list[int] = []
        self.home = False  # a path to the base (else to a cell to cover)

    def set(self, path: list[int], home: bool) -> None:
        self.cells = path[::-1]
        self.home = home

    def clear(self) -> None:
        self.cells = []

    def next_cell(self, codes: bytes, width: int, pos: int, goal: Optional[int]) -> Optional[int]:
        """The next cell of the plan if the plan still holds at ``pos``, else ``None`` (replan)."""
        cells = self.cells
        if cells and cells[-1] == pos:  # the last step went as planned
            cells.pop()
        if not cells:
            return None
        nxt, end = cells[-1], cells[0]
        adjacent = abs(nxt - pos) == width or (abs(nxt - pos) == 1 and nxt // width == pos // width)
        if not adjacent or codes[nxt] == OBSTACLE:  # off course, or the next cell was a bump
            return None
        if self.home and end != goal:
            return None
        if not self.home and not OPEN[codes[end]]:  # the target got covered or is an obstacle
            return None
        return nxt


def batch_view(td: TensorDictBase) -> tuple[Any, ...]:
    """``(known [B, H, W] numpy int8, positions, bases, new-episode flags)`` of a step, flattened."""
    if "known_map" not in td.keys():
        raise KeyError(
            "classical baselines read 'known_map': build the env with include_known_map=True"
        )
    known = td.get("known_map")
    height, width = known.shape[-2:]
    known = known.reshape(-1, height, width).to("cpu", torch.int8).numpy()
    pos = td.get("position").reshape(-1, 2).tolist()
    base = td.get("base").reshape(-1, 2).tolist() if "base" in td.keys() else [p for p in pos]
    steps = td.get("step_count") if "step_count" in td.keys() else None
    new = [False] * len(pos) if steps is None else (steps.reshape(-1) == 0).tolist()
    return known, pos, base, new


def write_action(td: TensorDictBase, actions: list[int]) -> TensorDictBase:
    device = td.get("position").device
    td.set("action", torch.tensor(actions, dtype=torch.long, device=device).reshape(td.batch_size))
    return td


# ----------------------------------------------------------------------------------------------
# Policies
# ----------------------------------------------------------------------------------------------


class RandomPolicy(TensorDictModuleBase):
    """Uniformly random actions from a private seeded generator (same seed, same actions).

    Args:
        env: the env it acts in (unused beyond the interface; the batch shape is read per call).
        seed: seed of the policy's own ``torch.Generator``.
    """

    def __init__(self, env: Any = None, seed: int = 0):
        super().__init__()
        self.in_keys = ["position"]
        self.out_keys = ["action"]
        self.generator = torch.Generator().manual_seed(int(seed))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.get("position").reshape(-1, 2).shape[0]
        actions = torch.randint(0, 4, (n,), generator=self.generator)
        return write_action(td, actions.tolist())


class PlannerPolicy(TensorDictModuleBase):
    """Shared machinery of the planning baselines: per-robot plans, covering, heading home.

    A subclass gives :meth:`local_action`, the move it makes without planning (``None`` = no open
    neighbour to take); otherwise the robot walks the shortest path to the nearest open cell, and
    when none is reachable it walks home and stays there.
    """

    def __init__(self, env: Any = None):
        super().__init__()
        self.in_keys = ["known_map", "position", "base", "step_count"]
        self.out_keys = ["action"]
        self._plans: list[Plan] = []
        self._heading: list[int] = []
        self._exhausted: list[bool] = []  # nothing reachable left to cover (stop searching)

    def _reset_robot(self, b: int) -> None:
        self._plans[b].clear()
        self._heading[b] = UP
        self._exhausted[b] = False

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        known, pos, base, new = batch_view(td)
        n, height, width = known.shape
        while len(self._plans) < n:
            self._plans.append(Plan())
            self._heading.append(UP)
            self._exhausted.append(False)
        actions = []
        for b in range(n):
            if new[b]:
                self._reset_robot(b)
            codes = known[b].tobytes()
            cell = pos[b][0] * width + pos[b][1]
            home = base[b][0] * width + base[b][1]
            a = self._act(b, codes, height, width, cell, home)
            self._heading[b] = a
            actions.append(a)
        return write_action(td, actions)

    def local_action(self, b: int, codes: bytes, height: int, width: int, cell: int) -> Optional[int]:
        raise NotImplementedError

    def _act(self, b: int, codes: bytes, height: int, width: int, cell: int, home: int) -> int:
        plan = self._plans[b]
        a = self.local_action(b, codes, height, width, cell)
        if a is not None:
            plan.clear()
            self._exhausted[b] = False
            return a
        nxt = plan.next_cell(codes, width, cell, home)
        if nxt is None and not self._exhausted[b]:
            path = shortest_path(codes, height, width, cell, NOT_OBSTACLE, target=OPEN)
            if path:
                plan.set(path, home=False)
                nxt = path[0]
            else:
                self._exhausted[b] = True
        if nxt is None:  # nothing reachable left to cover: go home and stay
            if cell == home:
                plan.clear()
                return stay_action(codes, height, width, cell)
            path = shortest_path(codes, height, width, cell, KNOWN_FREE, goal=home)
            if not path:  # no known way home (only with dynamic obstacles): wait here
                return stay_action(codes, height, width, cell)
            plan.set(path, home=True)
            nxt = path[0]
        return step_action(cell, nxt, width)


class FrontierPolicy(PlannerPolicy):
    """Nearest-frontier exploration: always head for the closest cell still to cover.

    A target is any cell that is neither visited nor a known obstacle (unknown or known free);
    paths may cross any cell not known to be an obstacle. An adjacent target is taken at once
    (preferring a known-free one, then the current heading, then action order: ours), else the
    cached shortest path is followed, replanned on discovery. Moving into an unknown cell may
    bump; the robot then knows it is an obstacle and replans.

    Args:
        env: the env it acts in (unused beyond the interface; sizes are read per call).
    """

    def tie_key(self, codes: bytes, height: int, width: int, nb: int, a: int, heading: int) -> tuple:
        """The key that orders the adjacent open cells (the smallest is taken; action order last)."""
        return (codes[nb] != FREE, a != heading)

    def local_action(self, b: int, codes: bytes, height: int, width: int, cell: int) -> Optional[int]:
        best, best_key = None, None
        heading = self._heading[b]
        for a in range(4):
            nb = neighbour(cell, a, height, width)
            if nb is None or not OPEN[codes[nb]]:
                continue
            key = self.tie_key(codes, height, width, nb, a, heading)
            if best_key is None or key < best_key:
                best, best_key = a, key
        return best


def open_neighbours(codes: bytes, height: int, width: int, cell: int) -> int:
    """How many 4-neighbours of ``cell`` are still to cover (unknown or known free, not visited)."""
    n = 0
    for a in range(4):
        nb = neighbour(cell, a, height, width)
        if nb is not None and OPEN[codes[nb]]:
            n += 1
    return n


class WarnsdorffPolicy(FrontierPolicy):
    """Nearest-frontier exploration with Warnsdorff's tie-break (ours; docs/research/neural.md).

    As :class:`FrontierPolicy`, but of the adjacent open cells it takes the one with the fewest open
    neighbours of its own (Warnsdorff's rule for knight's tours: the most constrained square
    first), then the current heading, then action order. A cell with few open neighbours is one
    the robot would otherwise leave behind and walk back for (a corridor's end, a corner, a cell
    beside a wall), so it clears those on the way instead of at the end.
    """

    def tie_key(self, codes: bytes, height: int, width: int, nb: int, a: int, heading: int) -> tuple:
        return (open_neighbours(codes, height, width, nb), a != heading)


class BoustrophedonPolicy(PlannerPolicy):
    """Boustrophedon sweeping with backtracking (BA*-like).

    Motion priority up, down, right, left (BA*'s north-south-east-west): the robot runs along a
    column while the cell ahead is open (not visited, not a known obstacle), and at the column's
    end shifts one column right, where the priority turns it back the other way. With no open
    neighbour it backtracks along the shortest known path to the nearest open cell (the
    frontier's planner) and resumes sweeping there. An unknown cell counts as open, so a sweep
    may bump into obstacles it discovers.

    Args:
        env: the env it acts in (unused beyond the interface; sizes are read per call).
    """

    PRIORITY = (UP, DOWN, RIGHT, LEFT)

    def local_action(self, b: int, codes: bytes, height: int, width: int, cell: int) -> Optional[int]:
        for a in self.PRIORITY:
            nb = neighbour(cell, a, height, width)
            if nb is not None and OPEN[codes[nb]]:
                return a
        return None
