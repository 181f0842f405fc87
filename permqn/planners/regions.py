"""Region decisions as a per-step policy: the macro steps of :class:`permqn.envs.regions.RegionEnv`
emitted one action at a time, so a region agent runs where every other policy runs (``eval.py``,
:func:`permqn.evaluation.episodes.evaluate_maps`).

:class:`RegionStepPolicy` keeps, per robot, the region it works on and the steps walked in the
current macro step. At a decision point (a new episode, or the last macro step over) it picks a
region with :meth:`RegionStepPolicy.decide` and then emits the actions of
:class:`permqn.envs.regions.RegionExplorer` until that macro step ends -- the same explorer, the
same ``step_cap`` and the same redirect of an invalid target as the env, so an episode walks
exactly the steps of the :class:`~permqn.envs.regions.RegionEnv` episode with the same decisions.

:class:`NearestRegionStepPolicy` (``make_baseline("nearest-region")``) decides for the region of the
nearest open cell; with the explorer's defaults it walks warnsdorff's steps (the reference of what a
learned region choice adds). The learned agent's subclass lives in
:mod:`permqn.learners.region_qnet`.

The policy reads the env's world (the known map, positions, headings, bases: what the robot has
sensed), never the true map. When nothing reachable is left to cover it stays (a bump into a known
obstacle or the map edge).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.envs.regions import (DEFAULT_MARGIN, RegionExplorer, reachable_open, region_masks,
                                 region_observation)
from permqn.planners.classical import stay_action, write_action

__all__ = ["RegionStepPolicy", "NearestRegionStepPolicy", "DEFAULT_REGION"]

#: The region side of ``make_baseline("nearest-region")``.
DEFAULT_REGION = 8


class RegionStepPolicy(TensorDictModuleBase):
    """Per-step actions of region decisions over a :class:`permqn.envs.coverage.CoverageEnv` (module
    docstring). Subclasses give :meth:`decide`.

    Args:
        env: the env it acts in (the paper's task; the policy reads ``env.world``).
        region: the region side ``G``.
        step_cap: most steps of one macro step (default ``4 * G * G``, as :class:`RegionEnv`).
        margin: the explorer's margin (:class:`permqn.envs.regions.RegionExplorer`).
    """

    reads_observation = False  # it reads the world, not the env's observation

    def __init__(self, env: Any, region: int = DEFAULT_REGION, step_cap: Optional[int] = None,
                 margin: Optional[int] = DEFAULT_MARGIN):
        super().__init__()
        self.in_keys = ["position"]
        self.out_keys = ["action"]
        self.env = env
        self.region = int(region)
        self.step_cap = int(step_cap) if step_cap is not None else 4 * self.region * self.region
        self.explorer = RegionExplorer(env.H, env.W, self.region, margin=margin)
        self.n_regions = self.explorer.n_cols * (-(-env.H // self.region))
        self._target: list[Optional[int]] = [None] * env.B
        self._k = [0] * env.B
        #: per robot, the regions decided in the current episode (for tests and plots)
        self.decisions: list[list[int]] = [[] for _ in range(env.B)]

    def decide(self, robots: Sequence[int], codes: torch.Tensor, pos: torch.Tensor, base: torch.Tensor,
               open_cells: np.ndarray, mask: np.ndarray) -> list[int]:
        """The regions chosen for ``robots`` (a list of robot indices) from the whole batch's known maps
        ``codes`` ``[B, H, W]``, positions, bases, reachable open cells ``[B, H, W]`` and masks ``[B, R]``
        (rows of robots not deciding are stale). An invalid choice is redirected to the nearest region."""
        raise NotImplementedError

    def observation(self, codes: torch.Tensor, pos: torch.Tensor, base: torch.Tensor,
                    open_cells: np.ndarray) -> torch.Tensor:
        """The :class:`RegionEnv` observation ``[B, C, Hp, Wp]`` of the batch."""
        return region_observation(codes, pos, base, torch.from_numpy(open_cells), self.region)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        w = self.env.world
        B = w.B
        codes_t, pos_t = w.codes.cpu(), w.pos.cpu()
        codes, pos = codes_t.numpy(), pos_t.numpy()
        heading = w.heading.cpu().tolist()
        steps = w.steps.reshape(-1).cpu().tolist()
        for b in range(B):
            if steps[b] == 0:  # a new episode
                self._target[b] = None
                self.decisions[b] = []
                self.explorer.reset(b)
        actions = [0] * B
        pending = list(range(B))
        for _ in range(2):  # a decision walks at least one step, so a second round settles every robot
            need = [b for b in pending if self._target[b] is None]
            if need:
                self._decide(need, codes_t, pos_t, w.base.cpu(), codes, pos)
            left = []
            for b in pending:
                t = self._target[b]
                a = None
                if t is not None and self._k[b] < self.step_cap:
                    a = self.explorer.next_action(b, codes[b], pos[b], heading[b], t)
                if a is None:
                    if t is None:  # nothing reachable left to cover: stay
                        actions[b] = stay_action(codes[b].tobytes(), w.H, w.W, int(pos[b, 0]) * w.W + int(pos[b, 1]))
                    else:
                        self._target[b] = None
                        left.append(b)
                    continue
                actions[b] = a
                self._k[b] += 1
            pending = left
            if not pending:
                break
        for b in pending:
            actions[b] = stay_action(codes[b].tobytes(), w.H, w.W, int(pos[b, 0]) * w.W + int(pos[b, 1]))
        return write_action(td, actions)

    def _decide(self, robots: list[int], codes_t: torch.Tensor, pos_t: torch.Tensor, base_t: torch.Tensor,
                codes: np.ndarray, pos: np.ndarray) -> None:
        open_cells = reachable_open(codes, pos)
        mask = region_masks(open_cells, self.region)
        chosen = self.decide(robots, codes_t, pos_t, base_t, open_cells, mask)
        for b, a in zip(robots, chosen):
            self.explorer.reset(b)
            if not (0 <= a < self.n_regions and mask[b, a]):
                a = self.explorer.nearest_region(codes[b], pos[b])
            self._target[b] = a
            self._k[b] = 0
            if a is not None:
                self.explorer.begin(b)
                self.decisions[b].append(a)


class NearestRegionStepPolicy(RegionStepPolicy):
    """The region of the nearest open cell at every decision (``make_baseline("nearest-region")``)."""

    def decide(self, robots, codes, pos, base, open_cells, mask) -> list[int]:
        return [-1] * len(robots)  # redirected to the nearest region
