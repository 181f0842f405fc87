"""Decisions at the level of regions: a torchrl env whose action is a coarse cell of the map.

:class:`RegionEnv` wraps a batched :class:`permqn.envs.coverage.CoverageEnv`. A ``G x G``-cell grid of
regions is laid over the map (padded with obstacles to a multiple of ``G``, so any map size works:
``ceil(H / G) x ceil(W / G)`` regions). One macro step: the robot's low-level explorer
(:class:`RegionExplorer`) walks to the chosen region's nearest *open* cell (unknown, or known free
and not visited) and covers from there by Warnsdorff's rule (an adjacent open cell with the fewest
open neighbours, on either side of the region's edge) until it reaches a dead end (no adjacent open
cell), the region has no open cell left, the episode ends, or ``step_cap`` steps were walked. Then
the next decision. :mod:`permqn.planners.regions` emits the same steps one action at a time.

A macro step's ``reward`` is the sum of the underlying env's per-step rewards (the paper's Eqs 2-10
as :func:`permqn.paper.rewards.reward_terms` computes them) and ``macro_steps`` its number of steps
``k``, so a learner discounts the bootstrap by ``gamma ** k`` (a semi-MDP).

``action_mask`` (bool, one per region) marks the valid targets: regions that hold an open cell
reachable from the robot over cells not known to be obstacles. An invalid target (a random action of
``check_env_specs``) is redirected to the region of the nearest open cell, so every macro step of an
episode that has not ended walks at least one step.

Batching: the B robots' macro steps run side by side; a robot whose macro step ended waits while the
others walk. The world steps every robot at once, so a waiting robot's state is saved before each
step and written back after it (masks over the batch, the simplest correct form; the cost is a copy
of the waiting robots' known maps per step).

The observation (``[C, Hp, Wp]`` uint8, 0 or 1) is a per-pixel image of the whole known map, with
the channels of :data:`REGION_CHANNELS`. Only the paper's task is supported (no missions, no dynamic
obstacles, no guide shaping).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from scipy import ndimage
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from permqn.envs.coverage import CoverageEnv
from permqn.world.cells import FREE, NEIGHBOUR_OFFSETS, OBSTACLE, UNKNOWN, VISITED
from permqn.world.search import shortest_path

__all__ = ["RegionEnv", "RegionExplorer", "DEFAULT_MARGIN", "REGION_CHANNELS", "region_observation", "region_masks",
           "region_of"]

#: The observation's channels, in order: known free not visited, known obstacle (and padding),
#: visited, unknown, the robot, its base, the frontier (unknown cells next to a known free or visited
#: cell) and the open cells the robot can reach (what the action mask is made of).
REGION_CHANNELS = ("free", "obstacle", "visited", "unknown", "robot", "base", "frontier", "reachable_open")

#: The world's state a step writes, per robot (what a waiting robot gets back).
_STEP_STATE = ("pos", "heading", "energy", "steps", "path", "bumps", "revisits", "n_visited", "t90", "t99",
               "known", "visited", "codes")

#: Per cell code (0-3, plus 4 = open outside the target region): may a path pass / end there.
_PASS = (True, True, False, True, True)
_OPEN_IN_REGION = (True, True, False, False, False)
_OPEN = (True, True, False, False, True)
_OUTSIDE = 4

#: How far outside its region the explorer takes an adjacent open cell (None: anywhere).
DEFAULT_MARGIN: Optional[int] = None


def padded_size(n: int, region: int) -> int:
    """``n`` rounded up to a multiple of ``region``."""
    return -(-n // region) * region


def region_of(row: int, col: int, region: int, n_cols: int) -> int:
    """The region index (row-major over the coarse grid) of cell ``(row, col)``."""
    return (row // region) * n_cols + col // region


def reachable_open(codes: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Bool ``[B, H, W]``: open cells (unknown, or free not visited) in the component of cells not
    known to be obstacles that holds each robot (``codes`` carry ``VISITED``)."""
    B = codes.shape[0]
    passable = codes != OBSTACLE
    out = np.zeros(codes.shape, dtype=bool)
    for b in range(B):
        labels, _ = ndimage.label(passable[b])
        lab = labels[pos[b, 0], pos[b, 1]]
        if lab:
            out[b] = (labels == lab) & ((codes[b] == UNKNOWN) | (codes[b] == FREE))
    return out


def region_masks(open_cells: np.ndarray, region: int) -> np.ndarray:
    """Bool ``[B, R]``: regions (row-major) that hold at least one of ``open_cells`` ``[B, H, W]``."""
    B, H, W = open_cells.shape
    Hp, Wp = padded_size(H, region), padded_size(W, region)
    pad = np.zeros((B, Hp, Wp), dtype=bool)
    pad[:, :H, :W] = open_cells
    return pad.reshape(B, Hp // region, region, Wp // region, region).any((2, 4)).reshape(B, -1)


def region_observation(codes: torch.Tensor, pos: torch.Tensor, base: torch.Tensor, open_cells: torch.Tensor,
                       region: int) -> torch.Tensor:
    """The per-pixel feature image ``[B, C, Hp, Wp]`` uint8 (channels :data:`REGION_CHANNELS`) of known
    maps ``codes`` ``[B, H, W]`` (with ``VISITED``), padded with obstacles to a multiple of ``region``."""
    B, H, W = codes.shape
    Hp, Wp = padded_size(H, region), padded_size(W, region)
    pad = torch.full((B, Hp, Wp), OBSTACLE, dtype=torch.int8, device=codes.device)
    pad[:, :H, :W] = codes
    unknown = pad == UNKNOWN
    seen_free = (pad == FREE) | (pad == VISITED)
    near = torch.zeros_like(seen_free)
    near[:, 1:] |= seen_free[:, :-1]
    near[:, :-1] |= seen_free[:, 1:]
    near[:, :, 1:] |= seen_free[:, :, :-1]
    near[:, :, :-1] |= seen_free[:, :, 1:]
    idx = torch.arange(B, device=codes.device)
    robot = torch.zeros_like(unknown)
    robot[idx, pos[:, 0], pos[:, 1]] = True
    home = torch.zeros_like(unknown)
    home[idx, base[:, 0], base[:, 1]] = True
    reach = torch.zeros_like(unknown)
    reach[:, :H, :W] = open_cells
    planes = (pad == FREE, pad == OBSTACLE, pad == VISITED, unknown, robot, home, unknown & near, reach)
    return torch.stack(planes, 1).to(torch.uint8)

class RegionExplorer:
    """The low-level explorer of :class:`RegionEnv`, per robot: the actions of one macro step.

    A macro step on region ``t`` (its *core*: the ``G x G`` block) has two phases. *Reaching*: unless an
    open cell (unknown, or known free and not visited) of the core is adjacent, the robot walks the
    shortest path (over cells not known to be obstacles) to the core's nearest open cell; if the path
    breaks (its next cell or its end turned out to be an obstacle) the macro step ends, so the next
    decision sees what was found. *Working*: once an open cell of the core was adjacent, the robot
    takes an adjacent open cell by Warnsdorff's tie-break over all open cells -- the fewest open
    neighbours of its own, then (with ``prefer_inside``) a cell of the core, then the current heading,
    then action order -- so a pocket or a row just across the region's edge is taken on the way
    instead of being walked back for later; only cells within ``margin`` cells of the core count
    (``None``: any). The macro step ends when no such cell is adjacent (a dead end: where to go next
    is the decision) or when the core holds no open cell (the region is finished).

    With the nearest region as the decision (:meth:`nearest_region`), the defaults walk exactly the
    steps of :class:`permqn.planners.classical.WarnsdorffPolicy`: the decisions fall where that
    planner's nearest-frontier jumps are, so a learned choice changes only where to go from a dead
    end or a finished region. The state kept per robot is the reaching path and the phase.
    """

    def __init__(self, height: int, width: int, region: int, margin: Optional[int] = DEFAULT_MARGIN,
                 prefer_inside: bool = False):
        self.H, self.W, self.region = int(height), int(width), int(region)
        self.margin = None if margin is None else int(margin)
        self.n_cols = padded_size(self.W, self.region) // self.region
        self.prefer_inside = bool(prefer_inside)
        self.plans: dict[int, list[int]] = {}
        self.arrived: dict[int, bool] = {}

    def reset(self, b: Optional[int] = None) -> None:
        """Forget robot ``b``'s cached path (every robot's with ``None``)."""
        if b is None:
            self.plans.clear()
            self.arrived.clear()
        else:
            self.plans.pop(b, None)
            self.arrived.pop(b, None)

    def bounds(self, t: int) -> tuple[int, int, int, int]:
        """``(r0, r1, c0, c1)``: the rows ``r0 <= r < r1`` and columns of region ``t``'s core."""
        r, c = divmod(t, self.n_cols)
        G = self.region
        return r * G, min((r + 1) * G, self.H), c * G, min((c + 1) * G, self.W)

    def nearest_region(self, codes: np.ndarray, pos) -> Optional[int]:
        """The region of the nearest open cell (known shortest path) from ``pos``; ``None`` when no
        open cell is reachable."""
        r, c = int(pos[0]), int(pos[1])
        path = shortest_path(codes.tobytes(), self.H, self.W, r * self.W + c, _PASS, target=_OPEN)
        if not path:
            return None
        return region_of(path[-1] // self.W, path[-1] % self.W, self.region, self.n_cols)

    def begin(self, b: int) -> None:
        """Start a macro step of robot ``b``: it first walks to its target."""
        self.arrived[b] = False
        self.plans.pop(b, None)

    def next_action(self, b: int, codes: np.ndarray, pos, heading: int, t: int) -> Optional[int]:
        """The next action of robot ``b`` (known map ``codes`` ``[H, W]`` with ``VISITED``, at ``pos``,
        heading ``heading``) working on region ``t``, or ``None`` when the macro step is over."""
        H, W = self.H, self.W
        r0, r1, c0, c1 = self.bounds(t)
        core = codes[r0:r1, c0:c1]
        if not ((core == UNKNOWN) | (core == FREE)).any():
            self.plans.pop(b, None)
            return None
        r, c = int(pos[0]), int(pos[1])
        cell = r * W + c
        m = self.margin

        def open_at(rr: int, cc: int) -> bool:
            return 0 <= rr < H and 0 <= cc < W and (codes[rr, cc] == UNKNOWN or codes[rr, cc] == FREE)

        def in_core(rr: int, cc: int) -> bool:
            return r0 <= rr < r1 and c0 <= cc < c1

        best, best_key, core_adjacent = None, None, False
        for a, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
            rr, cc = r + dr, c + dc
            if not open_at(rr, cc):
                continue
            inside = in_core(rr, cc)
            core_adjacent |= inside
            if not inside and m is not None and not (r0 - m <= rr < r1 + m and c0 - m <= cc < c1 + m):
                continue
            n_open = sum(open_at(rr + er, cc + ec) for er, ec in NEIGHBOUR_OFFSETS)
            key = (n_open, self.prefer_inside and not inside, a != heading)
            if best_key is None or key < best_key:
                best, best_key = a, key
        if core_adjacent:
            self.arrived[b] = True
        if self.arrived.get(b, True):  # working: an adjacent open cell, else the macro step is over
            self.plans.pop(b, None)
            return best
        plan = self.plans.get(b)
        if plan is not None:  # walking to the target: the path holds while its next cell is adjacent
            if plan and plan[-1] == cell:  # and its end still open, else the macro step is over
                plan.pop()
            if not plan:
                return None
            nxt, end = plan[-1], plan[0]
            adjacent = abs(nxt - cell) == W or (abs(nxt - cell) == 1 and nxt // W == r)
            if not adjacent or codes[nxt // W, nxt % W] == OBSTACLE or not open_at(*divmod(end, W)):
                self.plans.pop(b, None)
                return None
        else:
            remapped = codes.copy()
            outside = np.ones((H, W), dtype=bool)
            outside[r0:r1, c0:c1] = False
            remapped[outside & ((codes == UNKNOWN) | (codes == FREE))] = _OUTSIDE
            path = shortest_path(remapped.tobytes(), H, W, cell, _PASS, target=_OPEN_IN_REGION)
            if not path:
                return None
            plan = path[::-1]
        self.plans[b] = plan
        nxt = plan[-1]
        return NEIGHBOUR_OFFSETS.index((nxt // W - r, nxt % W - c))

class RegionEnv(EnvBase):
    """Coverage with one decision per region (module docstring): a torchrl env over a ``CoverageEnv``.

    Args:
        base: the underlying env (batched or not; the paper's task: no missions, no dynamic
            obstacles, ``guide_shaping = 0``). The wrapper drives its world directly.
        region: side ``G`` of a region in cells.
        step_cap: most steps of one macro step (default ``4 * G * G``).
        margin: how far outside the region the explorer takes adjacent open cells (``None``: any;
            :class:`RegionExplorer`).

    Keys of a step (besides ``done``/``terminated``/``truncated`` and ``reward``): ``observation``
    (uint8 ``[C, Hp, Wp]``), ``action_mask`` (bool ``[R]``), ``macro_steps`` (long ``[1]``, 0 at a
    reset), ``position``, ``step_count``, ``path_length``, ``n_visited``, ``n_free`` and ``coverage``
    after the macro step.
    """

    def __init__(self, base: CoverageEnv, *, region: int = 8, step_cap: Optional[int] = None,
                 margin: Optional[int] = DEFAULT_MARGIN):
        if base.missions.active or base.n_dynamic or base.reward_cfg.guide_shaping > 0:
            raise ValueError("RegionEnv supports the paper's task only (no missions, no dynamic obstacles, "
                             "no guide shaping)")
        if region < 1:
            raise ValueError(f"region must be >= 1, got {region}")
        super().__init__(device=base.device, batch_size=base.batch_size)
        self.base = base
        self.B, self.H, self.W = base.B, base.H, base.W
        self.region = int(region)
        self.step_cap = int(step_cap) if step_cap is not None else 4 * self.region * self.region
        self.Hp, self.Wp = padded_size(self.H, self.region), padded_size(self.W, self.region)
        self.n_rows, self.n_cols = self.Hp // self.region, self.Wp // self.region
        self.n_regions = self.n_rows * self.n_cols
        self.explorer = RegionExplorer(self.H, self.W, self.region, margin=margin)
        self._open: Optional[np.ndarray] = None
        #: per robot, the low-level actions of the last macro step (for tests and plots)
        self.last_actions: list[list[int]] = [[] for _ in range(self.B)]
        self._make_specs()

    # ------------------------------------------------------------------------------------------
    # specs
    # ------------------------------------------------------------------------------------------

    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        one = (*bs, 1)
        count = lambda: Unbounded(shape=one, dtype=torch.long, device=dev)  # noqa: E731
        self.observation_spec = Composite(
            observation=Bounded(0, 1, shape=(*bs, len(REGION_CHANNELS), self.Hp, self.Wp), dtype=torch.uint8,
                                device=dev),
            action_mask=Categorical(2, shape=(*bs, self.n_regions), dtype=torch.bool, device=dev),
            position=Bounded(0, max(self.H, self.W) - 1, shape=(*bs, 2), dtype=torch.long, device=dev),
            macro_steps=count(), step_count=count(), path_length=count(), n_visited=count(), n_free=count(),
            coverage=Bounded(0.0, 1.0, shape=one, dtype=torch.float32, device=dev),
            shape=bs, device=dev,
        )
        self.action_spec = Categorical(self.n_regions, shape=bs, dtype=torch.long, device=dev)
        self.reward_spec = Unbounded(shape=one, dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            shape=bs, device=dev,
        )

    def _set_seed(self, seed: Optional[int]) -> None:
        self.base.set_seed(seed)

    # ------------------------------------------------------------------------------------------
    # reset and step
    # ------------------------------------------------------------------------------------------

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        reset = None
        if tensordict is not None and "_reset" in tensordict.keys():
            reset = tensordict.get("_reset").reshape(self.B)
        if reset is None or bool(reset.all()):
            self.base.reset()
            reset = torch.ones(self.B, dtype=torch.bool)
        else:
            self.base.reset(TensorDict(_reset=reset.reshape(*self.batch_size, 1), batch_size=self.batch_size,
                                       device=self.device))
        for b in reset.nonzero().reshape(-1).tolist():
            self.explorer.reset(b)
        zeros = torch.zeros(self.B, 1, dtype=torch.long, device=self.device)
        done = torch.zeros(self.B, 1, dtype=torch.bool, device=self.device)
        return self._output(zeros, done=done, terminated=done.clone(), truncated=done.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.B).tolist()
        w, B = self.base.world, self.B
        target = [self._valid_target(b, a) for b, a in enumerate(action)]
        active = torch.tensor([t is not None for t in target], dtype=torch.bool)
        reward = torch.zeros(B, dtype=torch.float64)
        k = torch.zeros(B, dtype=torch.long)
        done = torch.zeros(B, dtype=torch.bool)
        terminated = torch.zeros(B, dtype=torch.bool)
        truncated = torch.zeros(B, dtype=torch.bool)
        self.last_actions = [[] for _ in range(B)]
        for b in active.nonzero().reshape(-1).tolist():
            self.explorer.begin(b)
        while True:
            codes = w.codes.cpu().numpy()
            pos = w.pos.cpu().numpy()
            heading = w.heading.cpu().tolist()
            actions = [0] * B
            for b in active.nonzero().reshape(-1).tolist():
                a = None if int(k[b]) >= self.step_cap else self.explorer.next_action(
                    b, codes[b], pos[b], heading[b], target[b])
                if a is None:
                    active[b] = False
                else:
                    actions[b] = a
            if not bool(active.any()):
                break
            wait = (~active).nonzero().reshape(-1).to(self.device)
            saved = {name: getattr(w, name)[wait].clone() for name in _STEP_STATE} if wait.numel() else None
            out = self.base.fast_step(torch.tensor(actions, dtype=torch.long, device=self.device), observation=False)
            if saved is not None:
                for name, value in saved.items():
                    getattr(w, name)[wait] = value
            act = active.to(self.device)
            reward += torch.where(act, out["reward"].reshape(B), 0.0).cpu().double()
            k += active.long()
            for b in active.nonzero().reshape(-1).tolist():
                self.last_actions[b].append(actions[b])
            step_done = out["done"].reshape(B).cpu() & active
            done |= step_done
            terminated |= out["terminated"].reshape(B).cpu() & active
            truncated |= out["truncated"].reshape(B).cpu() & active
            active &= ~step_done
        one = lambda t: t.reshape(B, 1).to(self.device)  # noqa: E731
        return self._output(one(k), reward=one(reward.float()), done=one(done), terminated=one(terminated),
                            truncated=one(truncated))

    # ------------------------------------------------------------------------------------------
    # the low-level explorer
    # ------------------------------------------------------------------------------------------

    def _valid_target(self, b: int, a: int) -> Optional[int]:
        """The region robot ``b`` works on for action ``a``: ``a`` if valid, else the region of its
        nearest open cell (``None`` when nothing is left to cover)."""
        if self._open is not None and 0 <= a < self.n_regions and self.mask_of(b)[a]:
            return a
        w = self.base.world
        self.explorer.reset(b)
        return self.explorer.nearest_region(w.codes[b].cpu().numpy(), w.pos[b].tolist())

    def mask_of(self, b: int) -> np.ndarray:
        """Bool ``[R]``: the valid targets of robot ``b`` now."""
        return self._mask[b]

    def nearest_regions(self) -> torch.Tensor:
        """Long ``[B]``: the region of each robot's nearest open cell (by known shortest path; 0 where
        nothing is left): the choice of a nearest-frontier rule at the level of regions."""
        out = [self._valid_target(b, -1) for b in range(self.B)]
        return torch.tensor([0 if t is None else t for t in out], dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------------------------------
    # what a step returns
    # ------------------------------------------------------------------------------------------

    def _output(self, k: torch.Tensor, **flags) -> TensorDictBase:
        w, B = self.base.world, self.B
        codes = w.codes.cpu()
        pos = w.pos.cpu()
        self._open = reachable_open(codes.numpy(), pos.numpy())
        self._mask = region_masks(self._open, self.region)
        one = lambda t: t.reshape(B, 1).clone().to(self.device)  # noqa: E731
        out = {
            "observation": region_observation(codes, pos, w.base.cpu(), torch.from_numpy(self._open),
                                              self.region).to(self.device),
            "action_mask": torch.from_numpy(self._mask).to(self.device),
            "position": w.pos.clone(),
            "macro_steps": k,
            "step_count": one(w.steps), "path_length": one(w.path), "n_visited": one(w.n_visited),
            "n_free": one(w.n_free), "coverage": one(w.coverage()),
            **flags,
        }
        td = TensorDict(out, batch_size=torch.Size([B]), device=self.device)
        return td.squeeze(0) if len(self.batch_size) == 0 else td
