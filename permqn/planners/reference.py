"""The known-map references: planners that see the whole map, the lower anchor of results tables.

An online explorer cannot know where the obstacles are before it senses them; these planners are
told. They read ``env.true_map`` (and ``env.coverable``), which no other policy may: they are
reported beside the policies as references and are never competitors.

* :class:`KnownMapPolicy` (``known-map``) -- the known-map optimum: at the start of each episode it
  solves (or takes from the cache) a near-shortest open tour of the true map's coverable cells from
  the robot's base (:func:`permqn.planners.tour.solve_tour`: an open-path travelling-salesman tour
  over shortest-path distances) and walks it, cell by cell, along shortest paths over the true map.
  It never bumps, and its steps are the tour's (:attr:`permqn.planners.tour.Tour.steps`).
* :class:`KnownMapGreedyPolicy` (``known-map-greedy``) -- the frontier rule run on the true map: the
  shortest path to the nearest cell not yet visited, every time. A greedy offline tour: what a robot
  with a perfect map and a nearest-first rule achieves.
* :class:`KnownMapWarnsdorffPolicy` -- the greedy walk with Warnsdorff's tie-break: a teacher for
  imitation.
"""

from __future__ import annotations

import warnings
from typing import Any, Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.planners.classical import (FrontierPolicy, WarnsdorffPolicy, batch_view, stay_action, step_action,
                                       write_action)
from permqn.planners.tour import DEFAULT_EFFORT, Tour, solve_tour
from permqn.envs.coverage import FREE, OBSTACLE, VISITED
from permqn.world.search import shortest_path


class KnownMapGreedyPolicy(FrontierPolicy):
    """Nearest-unvisited-cell walk over the true map (privileged reference, not an online policy).

    Each step, the known map handed to the frontier rule is replaced by the true one: true
    obstacles (and everything outside the coverable component) as ``OBSTACLE``, coverable cells as
    ``FREE``, and the cells the robot has visited (read from ``"known_map"``) as ``VISITED``.

    Args:
        env: the env it acts in; its true maps and coverable masks are read at every call, so map
            changes at reset are followed.
    """

    def __init__(self, env: Any):
        super().__init__(env)
        if env is None:
            raise ValueError(f"{type(self).__name__} needs the env (it reads the true map)")
        self._env = env

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        known = td.get("known_map")
        shape = known.shape
        cover = self._env.coverable.to(known.device).reshape(shape)
        true_codes = torch.where(cover, FREE, OBSTACLE).to(known.dtype)
        td.set("known_map", torch.where(known == VISITED, known, true_codes))
        try:
            return super().forward(td)
        finally:
            td.set("known_map", known)


class KnownMapWarnsdorffPolicy(KnownMapGreedyPolicy):
    """The greedy known-map walk with :class:`permqn.planners.classical.WarnsdorffPolicy`'s tie-break (fewest open
    neighbours on the true map, then the heading, then action order). Privileged like
    :class:`KnownMapGreedyPolicy`: a *teacher* for imitation (``scripts/train_imitation.py --teacher
    known-map-warnsdorff``), never a competitor. Ours (docs/research/neural.md, "Guide actions")."""

    tie_key = WarnsdorffPolicy.tie_key


class KnownMapPolicy(TensorDictModuleBase):
    """The known-map optimum: walk a near-shortest covering tour of the true map (privileged reference).

    At a robot's first step of an episode (``step_count`` 0) the tour of its true map and base is
    solved (:func:`permqn.planners.tour.solve_tour`, deterministic, cached in memory per map and
    base) and the robot walks :attr:`~permqn.planners.tour.Tour.walk` move by move. If the robot is
    not where the walk expects (a wrapper such as :class:`permqn.planners.safety.SafeReturn` moved
    it, or a moving obstacle blocked it), it takes the shortest path over the true map to the next
    cell of the walk not yet visited and goes on from there. When the walk is done it heads for the
    base and stays there, as the classical planners do.

    Maps with more coverable cells than the solver's cap (:data:`permqn.planners.tour.MAX_CELLS`)
    have no tour: there the robot walks :class:`KnownMapGreedyPolicy`'s nearest-unvisited tour
    instead (with a warning), and :attr:`tours` holds the :class:`~permqn.planners.tour.Tour` with
    the lower bound and the reason.

    Args:
        env: the env it acts in; its true maps are read at each robot's episode start.
        effort: the solver's effort (kicks per coverable cell).
        seed: the solver's seed.
        max_cells: the solver's cap (default :data:`permqn.planners.tour.MAX_CELLS`).
    """

    #: it never reads ``"observation"`` (run_episodes skips rendering it)
    reads_observation = False

    def __init__(self, env: Any, effort: int = DEFAULT_EFFORT, seed: int = 0, max_cells: Optional[int] = None):
        super().__init__()
        if env is None:
            raise ValueError("KnownMapPolicy needs the env (it reads the true map)")
        self.in_keys = ["known_map", "position", "base", "step_count"]
        self.out_keys = ["action"]
        self._env = env
        self.effort = int(effort)
        self.seed = int(seed)
        self.max_cells = max_cells
        #: per robot: the tour of its current episode
        self.tours: list[Optional[Tour]] = []
        self._walks: list[list[int]] = []  # flat cells still to stand on, the current one first
        self._at: list[int] = []
        self._greedy: Optional[KnownMapGreedyPolicy] = None

    def _start(self, b: int, obstacle: np.ndarray, base: tuple[int, int], width: int) -> None:
        tour = solve_tour(obstacle, base, effort=self.effort, seed=self.seed, max_cells=self.max_cells)
        self.tours[b] = tour
        if not tour.solved:
            warnings.warn(f"known-map: {tour.message}; this robot walks the nearest-unvisited tour "
                          "(known-map-greedy) instead", stacklevel=2)
        self._walks[b] = [r * width + c for r, c in tour.walk] if tour.solved else []
        self._at[b] = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        known, pos, base, new = batch_view(td)
        n, height, width = known.shape
        while len(self.tours) < n:
            self.tours.append(None)
            self._walks.append([])
            self._at.append(0)
        true_map = None
        actions: list[Optional[int]] = []
        for b in range(n):
            if new[b] or self.tours[b] is None:
                if true_map is None:
                    true_map = self._env.true_map.reshape(-1, height, width).cpu().numpy()
                self._start(b, true_map[b], (int(base[b][0]), int(base[b][1])), width)
            if not self.tours[b].solved:
                actions.append(None)
                continue
            cell = pos[b][0] * width + pos[b][1]
            walk, at = self._walks[b], self._at[b]
            if at + 1 < len(walk) and walk[at] == cell:  # on the walk: its next move
                self._at[b] = at + 1
                actions.append(step_action(cell, walk[at + 1], width))
                continue
            cover = self._env.coverable.reshape(-1, height, width)[b].cpu().numpy().reshape(-1)
            codes = np.where(known[b].reshape(-1) == VISITED, VISITED, np.where(cover, FREE, OBSTACLE))
            actions.append(self._rejoin(b, codes.astype(np.int8).tobytes(), height, width, cell,
                                        base[b][0] * width + base[b][1]))
        if any(a is None for a in actions):  # a map above the solver's cap: the greedy walk
            if self._greedy is None:
                self._greedy = KnownMapGreedyPolicy(self._env)
            greedy = self._greedy(td).get("action").reshape(-1).tolist()
            actions = [g if a is None else a for a, g in zip(actions, greedy)]
        return write_action(td, actions)

    def _rejoin(self, b: int, codes: bytes, height: int, width: int, cell: int, home: int) -> int:
        """Off the walk, or at its end: the first move of a shortest path over the true map to the
        walk's next unvisited cell (the walk goes on from there), else home, else stay."""
        walk, at = self._walks[b], self._at[b]
        nxt = next((k for k in range(at, len(walk)) if codes[walk[k]] != VISITED), None)
        goal, rest = (home, []) if nxt is None else (walk[nxt], walk[nxt + 1:])
        path = shortest_path(codes, height, width, cell, PASSABLE, goal=goal)
        if not path:  # at home with nothing left (or no way there, only with moving obstacles)
            self._walks[b], self._at[b] = [cell], 0
            return stay_action(codes, height, width, cell)
        self._walks[b], self._at[b] = [cell] + path + rest, 1
        return step_action(cell, path[0], width)


#: Per cell code: may a path over the true-map codes pass through it (free or visited).
PASSABLE = tuple(code in (FREE, VISITED) for code in range(4))
