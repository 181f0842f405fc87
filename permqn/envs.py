"""The coverage world: a batched, torch-native torchrl ``EnvBase`` (SPEC sections 1 and 8).

``CoverageEnv`` steps B independent robots at once. All per-robot state lives in tensors of leading
dimension B (``[B, H, W]`` maps, ``[B, 2]`` positions, ...) and one step is a fixed sequence of
vectorized torch ops: there is no Python loop over robots or cells in ``_step``, so the same code
runs on CPU and on CUDA. Maps of different sizes in one batch are padded (top-left aligned) to a
common ``H x W`` with out-of-map cells, which the robot knows as obstacles from the start.

Cell codes (one table, used by the known map, baselines and plots):

========  =====  ===========================================
name      code   meaning
========  =====  ===========================================
UNKNOWN   0      never sensed
FREE      1      known free, not yet visited
OBSTACLE  2      known obstacle (bumped, sensed, or off-map)
VISITED   3      visited by the robot (known free)
========  =====  ===========================================

The observation (the network input, ``"observation"``, uint8 ``[C, L, L]`` with values 0-255 for
fractions 0-1) does not depend on the map size: for each scale ``s`` of ``obs_scales`` a robot-centred
``L x L`` view of ``s x s`` blocks (``s = 1`` is the raw local crop), plus, with ``obs_global``, the whole
map pooled to ``L x L``. Channels, in order (see :func:`observation_channels`):

* per robot-centred scale: known-free fraction, known-obstacle fraction (off-map counts as
  obstacle), visited fraction, base-in-block;
* scale 1 only: frontier (known free cell with an unknown 4-neighbour);
* global view: known-free, known-obstacle, visited, robot-in-block, base-in-block;
* with ``obs_guide`` (off by default): ``guide``, 1 at the robot's 4-neighbours in the local crop
  that start a shortest known path to the nearest target (an unknown cell or a known-free cell not
  yet visited), see :meth:`CoverageEnv.guide_moves`;
* with ``obs_home`` (off by default): ``home_distance``, a constant plane, the length of the shortest
  known path home as a fraction of the battery's capacity (1 when no known path leads home), so
  the network compares it with the battery plane (:mod:`permqn.missions`);
* two constant planes: battery fraction and step fraction (steps / max_steps).

Coarse views use world-aligned blocks (block ``(r // s, c // s)``) kept up to date incrementally,
so a step costs O(cells changed) to maintain them, independent of the map size.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from permqn import maps as maps_lib
from permqn import missions
from permqn.config import RewardConfig
from permqn.errors import InputError
from permqn.rewards import reward_terms

UNKNOWN, FREE, OBSTACLE, VISITED = 0, 1, 2, 3
CELL_CODES = {"unknown": UNKNOWN, "free": FREE, "obstacle": OBSTACLE, "visited": VISITED}

#: Actions in the paper's order: 0 = up (forward), 1 = down (backward), 2 = left, 3 = right.
ACTION_NAMES = ("up", "down", "left", "right")
MOVES = torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=torch.long)

REWARD_PART_KEYS = ("r_coverage", "r_energy", "r_path", "r_penalty", "r_terminal", "r_shaping", "w1", "w2", "w3")
STAT_KEYS = (
    "step_count", "path_length", "bumps", "revisits", "n_visited", "n_free",
    "t90", "t99", "energy_used", "at_base",
)


def observation_channels(obs_scales: Sequence[int], obs_global: bool, obs_guide: bool = False,
                         obs_home: bool = False) -> list[str]:
    """Names of the observation channels, in order, for the given view settings."""
    names = []
    for s in obs_scales:
        names += [f"s{s}/free", f"s{s}/obstacle", f"s{s}/visited", f"s{s}/base"]
        if s == 1:
            names.append("s1/frontier")
    if obs_global:
        names += ["global/free", "global/obstacle", "global/visited", "global/robot", "global/base"]
    if obs_guide:
        names.append("guide")
    if obs_home:
        names.append("home_distance")
    names += ["battery", "step_fraction"]
    return names


class CoverageEnv(EnvBase):
    """Batched full-coverage exploration of an unknown grid (SPEC section 1).

    Args:
        map_source: a map file path, a bool array/tensor (``[H, W]`` or ``[B, H, W]``, True =
            obstacle) or a :class:`permqn.maps.RandomMaps` (a fresh map for every episode).
        batch_size: ``()`` for one unbatched robot or ``(B,)`` for B robots.
        start: base cell ``(row, col)`` for every robot; ``None`` = a seeded random cell of the
            largest free component, drawn anew each episode.
        energy_budget: energy units per episode; ``None`` = ``budget_factor * n_free``.
        sensor_range: cells revealed ahead of the robot, stopping at the first obstacle.
        return_to_base: success also needs the robot back at the base.
        seed: seed of the env's private generators.
        device: torch device of all state (``"cuda"`` works when available).
        budget_factor: see ``energy_budget`` (default 3, as eval.py).
        max_steps: truncation horizon; ``None`` = twice the energy budget.
        reward: a :class:`permqn.config.RewardConfig` (default: its defaults).
        high_cost_density: fraction of free cells with terrain cost ``high_cost`` (0 = off).
        high_cost: energy drained by entering a high-cost cell; every other action costs 1.
        terrain_cost: explicit per-cell cost map ``[H, W]`` (overrides ``high_cost_density``).
        dynamic_obstacles: number of obstacles moving by a seeded random walk (0 = off).
        state_encoding: ``"position"`` (the paper's tabular state: cell index) or
            ``"position_neighbours"`` (cell index x 16 + a bit per neighbour that is visited or known
            obstacle).
        obs_crop: side ``L`` of each observation view (odd).
        obs_scales: block sizes of the robot-centred views.
        obs_global: add the whole-map pooled view.
        obs_guide: add the ``guide`` channel (ours, off by default): the moves that start a shortest
            path over the known map to the nearest unknown or unvisited known-free cell.
        dock: add action 4, dock (:mod:`permqn.missions`; off = the paper's four actions).
        recharge: maximum number of charges at the base (0 = off; implies ``dock`` and
            ``return_to_base``).
        charge_steps: steps one charge lasts (the docking step included).
        obs_home: add the ``home_distance`` observation channel.
        include_known_map: add ``"known_map"`` (int8 ``[H, W]`` cell codes) to every step, for the
            classical baselines and plots (off by default: it costs ``H*W`` bytes per step).
        map_name: name used in error messages when ``map_source`` is an array.
    """

    def __init__(
        self,
        map_source: Any,
        *,
        batch_size: Sequence[int] | torch.Size = (),
        start: Optional[Sequence[int]] = None,
        energy_budget: Optional[float] = None,
        sensor_range: int = 1,
        return_to_base: bool = False,
        seed: Optional[int] = None,
        device: Any = None,
        budget_factor: float = 3.0,
        max_steps: Optional[int] = None,
        reward: Optional[RewardConfig] = None,
        high_cost_density: float = 0.0,
        high_cost: float = 3.0,
        terrain_cost: Any = None,
        dynamic_obstacles: int = 0,
        state_encoding: str = "position",
        obs_crop: int = 11,
        obs_scales: Sequence[int] = (1, 3, 9),
        obs_global: bool = True,
        obs_guide: bool = False,
        dock: bool = False,
        recharge: int = 0,
        charge_steps: int = 1,
        obs_home: bool = False,
        include_known_map: bool = False,
        map_name: Optional[str] = None,
    ):
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise ValueError(f"CoverageEnv supports batch_size () or (B,), got {tuple(batch_size)}")
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(device=device, batch_size=batch_size)
        if sensor_range < 1:
            raise ValueError(f"sensor_range must be >= 1, got {sensor_range}")
        if obs_crop < 3 or obs_crop % 2 == 0:
            raise ValueError(f"obs_crop must be an odd number >= 3, got {obs_crop}")
        if state_encoding not in ("position", "position_neighbours"):
            raise ValueError(f"unknown state_encoding {state_encoding!r}")
        if any(int(s) < 1 for s in obs_scales):
            raise ValueError(f"obs_scales must be positive, got {list(obs_scales)}")
        self.B = int(batch_size[0]) if len(batch_size) else 1
        self.sensor_range = int(sensor_range)
        self.return_to_base = bool(return_to_base)
        self.budget_factor = float(budget_factor)
        self.fixed_budget = None if energy_budget is None else float(energy_budget)
        self.fixed_max_steps = max_steps
        self.reward_cfg = reward if reward is not None else RewardConfig()
        self.high_cost_density = float(high_cost_density)
        self.high_cost = float(high_cost)
        self.n_dynamic = int(dynamic_obstacles)
        self.state_encoding = state_encoding
        self.obs_crop = int(obs_crop)
        self.obs_scales = tuple(int(s) for s in obs_scales)
        self.obs_global = bool(obs_global)
        self.obs_guide = bool(obs_guide)
        self.include_known_map = bool(include_known_map)
        # [missions] dock / recharge / stranding rules and the known path home (permqn.missions)
        self.missions = missions.MissionRules(bool(dock), self.return_to_base, int(recharge), int(charge_steps))
        self.return_to_base, self.dock = self.missions.return_to_base, self.missions.dock
        self.obs_home = bool(obs_home)
        self._track_home = self.obs_home or self.missions.active
        self._needs_guide = self.obs_guide or self.reward_cfg.guide_shaping > 0
        self._moves = MOVES.to(device)

        # ---- map source -------------------------------------------------------------------
        self.random_maps: Optional[maps_lib.RandomMaps] = None
        self.map_name = map_name or "array"
        if isinstance(map_source, maps_lib.RandomMaps):
            self.random_maps = map_source
            H, W = map_source.max_shape
            fixed = None
            self.map_name = repr(map_source)
        else:
            if isinstance(map_source, (str, Path)):
                self.map_name = str(map_source)
                fixed = torch.as_tensor(maps_lib.load_map(map_source))
            else:
                fixed = torch.as_tensor(np.asarray(map_source)).bool()
            if fixed.dim() == 2:
                fixed = fixed.expand(self.B, *fixed.shape)
            if fixed.dim() != 3 or fixed.shape[0] != self.B:
                raise ValueError(
                    f"map array must be [H, W] or [B, H, W] with B = {self.B}, got {tuple(fixed.shape)}"
                )
            H, W = fixed.shape[-2:]
            for grid in fixed[:1] if _all_same(fixed) else fixed:
                maps_lib.validate_map(grid.numpy(), self.map_name, start)
        self.H, self.W = int(H), int(W)
        self.start = None if start is None else (int(start[0]), int(start[1]))
        if self.start is not None and not (0 <= self.start[0] < self.H and 0 <= self.start[1] < self.W):
            raise InputError(self.map_name, f"start {self.start} is outside the {self.H}x{self.W} map")
        self.n_states = self.H * self.W * (16 if state_encoding == "position_neighbours" else 1)

        if terrain_cost is not None:
            terrain_cost = torch.as_tensor(np.asarray(terrain_cost), dtype=torch.float32)
            if terrain_cost.shape[-2:] != (self.H, self.W):
                raise ValueError(f"terrain_cost must be [{self.H}, {self.W}], got {tuple(terrain_cost.shape)}")
        self._explicit_cost = terrain_cost

        # ---- observation geometry -------------------------------------------------------------
        L = self.obs_crop
        self._pool_scales = sorted({s for s in self.obs_scales if s > 1})
        self._global_scale = max(1, math.ceil(max(self.H, self.W) / L)) if self.obs_global else None
        if self._global_scale is not None and self._global_scale > 1:
            self._pool_scales = sorted(set(self._pool_scales) | {self._global_scale})
        self.channel_names = observation_channels(self.obs_scales, self.obs_global, self.obs_guide, self.obs_home)
        self.n_channels = len(self.channel_names)

        # ---- state buffers ------------------------------------------------------------------
        B = self.B
        z = lambda *shape, dtype=torch.long: torch.zeros(*shape, dtype=dtype, device=device)  # noqa: E731
        self._fixed = None if fixed is None else fixed.to(device).clone()
        self.register_buffer("_obstacle", z(B, H, W, dtype=torch.bool))
        self.register_buffer("_inside", z(B, H, W, dtype=torch.bool))
        self.register_buffer("_coverable", z(B, H, W, dtype=torch.bool))
        self.register_buffer("_known", z(B, H, W, dtype=torch.int8))
        self.register_buffer("_visited", z(B, H, W, dtype=torch.bool))
        self.register_buffer("_cost", torch.ones(B, H, W, device=device))
        for name in ("_pos", "_base"):
            self.register_buffer(name, z(B, 2))
        for name in ("_heading", "_steps", "_path", "_bumps", "_revisits", "_n_visited", "_n_free",
                     "_t90", "_t99", "_max_steps"):
            self.register_buffer(name, z(B))
        self.register_buffer("_energy", z(B, dtype=torch.float32))
        self.register_buffer("_gdist", z(B))  # distance to the nearest target (guide / shaping)
        self._guide_now: Optional[torch.Tensor] = None
        self.register_buffer("_budget", torch.ones(B, device=device))
        self.register_buffer("_dyn", z(B, max(self.n_dynamic, 0), 2))
        # [missions] charges started, charging steps left, stranded flag, home distance field
        for name in ("_charges", "_charge_left"):
            self.register_buffer(name, z(B))
        self.register_buffer("_stranded", z(B, dtype=torch.bool))
        self.register_buffer("_home_dist", torch.full((B, H, W) if self._track_home else (B, 0, 0), missions.NO_PATH,
                                                      dtype=torch.long, device=device))
        self.register_buffer("_home_free", z(*((B, H, W) if self._track_home else (B, 0, 0)), dtype=torch.bool))
        self._pools = {s: z(B, 3, -(-H // s), -(-W // s), dtype=torch.float32) for s in self._pool_scales}
        self._areas = {s: self._block_area(s) for s in self._pool_scales}

        self._cpu_gen = torch.Generator()
        self._gen = torch.Generator(device=device)
        self._make_specs()
        self.set_seed(0 if seed is None else int(seed))
        self._initialised = False

    # ------------------------------------------------------------------------------------------
    # specs and seeding
    # ------------------------------------------------------------------------------------------

    def _make_specs(self) -> None:
        bs, dev, L = self.batch_size, self.device, self.obs_crop
        one = (*bs, 1)
        obs = {
            "observation": Bounded(0, 255, shape=(*bs, self.n_channels, L, L), dtype=torch.uint8, device=dev),
            "position": Bounded(0, max(self.H, self.W) - 1, shape=(*bs, 2), dtype=torch.long, device=dev),
            "state": Bounded(0, self.n_states - 1, shape=bs, dtype=torch.long, device=dev),
            "battery": Bounded(0.0, 1.0, shape=one, dtype=torch.float32, device=dev),
            "energy": Unbounded(shape=one, dtype=torch.float32, device=dev),
            "base": Bounded(0, max(self.H, self.W) - 1, shape=(*bs, 2), dtype=torch.long, device=dev),
            "coverage": Bounded(0.0, 1.0, shape=one, dtype=torch.float32, device=dev),
            "free_unvisited": Categorical(2, shape=(*bs, 4), dtype=torch.bool, device=dev),
            "new_cell": Categorical(2, shape=one, dtype=torch.bool, device=dev),
            "bump": Categorical(2, shape=one, dtype=torch.bool, device=dev),
            "energy_used": Bounded(0.0, 1.0, shape=one, dtype=torch.float32, device=dev),
            "at_base": Categorical(2, shape=one, dtype=torch.bool, device=dev),
        }
        for key in ("step_count", "path_length", "bumps", "revisits", "n_visited", "n_free", "t90", "t99"):
            obs[key] = Unbounded(shape=one, dtype=torch.long, device=dev)
        for key in REWARD_PART_KEYS:
            obs[key] = Unbounded(shape=one, dtype=torch.float32, device=dev)
        if self.include_known_map:
            obs["known_map"] = Bounded(0, 3, shape=(*bs, self.H, self.W), dtype=torch.int8, device=dev)
        if self.missions.active:  # [missions]
            obs["stranded"] = Categorical(2, shape=one, dtype=torch.bool, device=dev)
            obs["charges"] = Unbounded(shape=one, dtype=torch.long, device=dev)
            obs["charging"] = Unbounded(shape=one, dtype=torch.long, device=dev)
        if self._track_home:
            obs["home_distance"] = Unbounded(shape=one, dtype=torch.long, device=dev)
        self.observation_spec = Composite(obs, shape=bs, device=dev)
        self.action_spec = Categorical(self.missions.n_actions, shape=bs, dtype=torch.long, device=dev)
        self.reward_spec = Unbounded(shape=one, dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )

    def _set_seed(self, seed: Optional[int]) -> None:
        seed = 0 if seed is None else int(seed)
        self._cpu_gen.manual_seed(seed)
        self._gen.manual_seed(seed + 1)
        self._np_rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------------------------------
    # reset
    # ------------------------------------------------------------------------------------------

    def _block_area(self, s: int) -> torch.Tensor:
        """Cells of each ``s x s`` block that lie inside the padded ``H x W`` grid."""
        rows = torch.clamp(self.H - torch.arange(0, self.H, s), max=s)
        cols = torch.clamp(self.W - torch.arange(0, self.W, s), max=s)
        return (rows[:, None] * cols[None, :]).float().to(self.device)

    def _new_maps(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Obstacle maps ``[n, H, W]`` for the envs ``idx`` being reset (with their in-map masks)."""
        n = idx.numel()
        if self.random_maps is not None:
            grids, inside = self.random_maps.sample_with_inside(n, self._cpu_gen)
            return grids.to(self.device), inside.to(self.device)
        grids = self._fixed[idx]
        return grids, torch.ones_like(grids)

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys() and self._initialised:
            mask = tensordict.get("_reset").reshape(self.B).to(self.device)
        idx = torch.arange(self.B, device=self.device) if mask is None else mask.nonzero().squeeze(-1)
        if idx.numel():
            self._reset_envs(idx)
        self._initialised = True
        if self._needs_guide:
            moves, dist = self._guide()
            self._gdist[idx] = dist[idx]
            self._guide_now = moves
        out = self._observe(new_cell=torch.ones(self.B, dtype=torch.bool, device=self.device),
                            bump=torch.zeros(self.B, dtype=torch.bool, device=self.device))
        zeros = torch.zeros(self.B, 1, device=self.device)
        for key in REWARD_PART_KEYS:
            out[key] = zeros
        done = torch.zeros(self.B, 1, dtype=torch.bool, device=self.device)
        out.update(done=done, terminated=done.clone(), truncated=done.clone())
        return self._wrap(out)

    def _reset_envs(self, idx: torch.Tensor) -> None:
        """Draw maps, bases, budgets, terrain and dynamic obstacles for the envs ``idx``."""
        grids, inside = self._new_maps(idx)
        n = idx.numel()
        grids_np = grids.cpu().numpy()
        bases, cover = [], []
        # Connected components are computed once per episode (not in the step), with scipy.
        for j in range(n):
            if self.start is not None:
                base = self.start
                if grids_np[j][base]:
                    raise InputError(self.map_name, f"start {base} is on an obstacle")
            else:
                base = maps_lib.pick_start(grids_np[j], self._np_rng)
            bases.append(base)
            cover.append(maps_lib.coverable_mask(grids_np[j], base))
        base_t = torch.tensor(bases, dtype=torch.long, device=self.device).reshape(n, 2)
        cover_t = torch.as_tensor(np.stack(cover), device=self.device)
        self._obstacle[idx] = grids
        self._inside[idx] = inside
        self._coverable[idx] = cover_t
        n_free = cover_t.flatten(1).sum(1)
        self._n_free[idx] = n_free
        self._base[idx] = base_t
        self._pos[idx] = base_t
        self._heading[idx] = 0
        for buf in (self._steps, self._path, self._bumps, self._revisits):
            buf[idx] = 0
        self._t90[idx] = -1
        self._t99[idx] = -1
        budget = (torch.full((n,), self.fixed_budget, device=self.device) if self.fixed_budget is not None
                  else self.budget_factor * n_free.float())
        self._budget[idx] = budget
        self._energy[idx] = budget
        self._max_steps[idx] = (
            torch.full((n,), int(self.fixed_max_steps), dtype=torch.long, device=self.device)
            if self.fixed_max_steps is not None
            else missions.mission_max_steps((2 * budget).ceil().long(), self.missions)  # [missions]
        )
        if self._explicit_cost is not None:
            self._cost[idx] = self._explicit_cost.to(self.device)
        elif self.high_cost_density > 0:
            high = torch.rand(n, self.H, self.W, generator=self._cpu_gen).to(self.device) < self.high_cost_density
            self._cost[idx] = torch.where(high & ~grids, self.high_cost, 1.0)
        # Knowledge: off-map (padding) is known obstacle, the base is visited.
        known = torch.where(inside, UNKNOWN, OBSTACLE).to(torch.int8)
        bi = torch.arange(n, device=self.device)
        known[bi, base_t[:, 0], base_t[:, 1]] = FREE
        visited = torch.zeros_like(grids)
        visited[bi, base_t[:, 0], base_t[:, 1]] = True
        self._known[idx] = known
        self._visited[idx] = visited
        self._n_visited[idx] = 1
        for s, pool in self._pools.items():
            pool[idx] = self._pool_from_scratch(known, visited, s)
        if self.n_dynamic:
            self._dyn[idx] = self._spawn_dynamic(grids, base_t)
        self._sense(idx)
        self._update_t_marks(idx)
        # [missions] a fresh episode: no charge used, not stranded, home field from the base
        self._charges[idx] = 0
        self._charge_left[idx] = 0
        self._stranded[idx] = False
        if self._track_home:
            free = self._known[idx] == FREE
            self._home_free[idx] = free
            self._home_dist[idx] = missions.home_distance_field(free, base_t)

    def _pool_from_scratch(self, known: torch.Tensor, visited: torch.Tensor, s: int) -> torch.Tensor:
        # Visited cells carry the FREE code, so channel 0 counts them as known free.
        chans = torch.stack([known == FREE, known == OBSTACLE, visited], 1).float()
        return torch.nn.functional.avg_pool2d(chans, s, s, ceil_mode=True, divisor_override=1)

    def _spawn_dynamic(self, grids: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        n = grids.shape[0]
        weights = (~grids).flatten(1).float()
        weights[torch.arange(n), base[:, 0] * self.W + base[:, 1]] = 0
        weights = weights + 1e-12  # maps with fewer free cells than obstacles still sample
        flat = torch.multinomial(weights.cpu(), self.n_dynamic, replacement=True, generator=self._cpu_gen)
        flat = flat.to(self.device)
        return torch.stack([flat // self.W, flat % self.W], -1)

    # ------------------------------------------------------------------------------------------
    # step
    # ------------------------------------------------------------------------------------------

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, dev = self.B, self.device
        action = tensordict.get("action").reshape(B).to(dev).long()
        ar = torch.arange(B, device=dev)
        p_prev = self._energy / self._budget
        # [missions] dock and charging: which robots hold still this step (permqn.missions)
        mp = missions.dock_phase(action, (self._pos == self._base).all(-1), self._charge_left, self._charges,
                                 self._n_visited >= self._n_free, self.missions)
        hold = mp["hold"]
        delta = self._moves[action.clamp(0, 3)]
        target = self._pos + delta
        in_map = (target[:, 0] >= 0) & (target[:, 0] < self.H) & (target[:, 1] >= 0) & (target[:, 1] < self.W)
        tr = target[:, 0].clamp(0, self.H - 1)
        tc = target[:, 1].clamp(0, self.W - 1)
        blocked = ~in_map | self._obstacle[ar, tr, tc] | self._dynamic_at(tr, tc)
        moved = ~blocked & ~hold
        bump = blocked & ~hold
        # A bump reveals the blocking cell (when it is on the grid at all).
        self._set_known(ar, tr, tc, torch.full_like(action, OBSTACLE), bump & in_map)
        self._pos = torch.where(moved[:, None], torch.stack([tr, tc], -1), self._pos)
        r, c = self._pos[:, 0], self._pos[:, 1]
        was_visited = self._visited[ar, r, c]
        new_cell = moved & ~was_visited
        revisit = moved & was_visited
        self._set_visited(ar, r, c, new_cell)
        # a copy: `action` is the caller's tensor, and reset writes here; a dock keeps the heading
        self._heading.copy_(torch.where(hold, self._heading, action))
        cost = torch.where(moved, self._cost[ar, r, c], torch.ones_like(self._energy))
        cost = torch.where(mp["free_step"], 0.0, cost)  # [missions] charging / docking at the base
        self._energy = (self._energy - cost).clamp(min=0.0)
        self._energy = missions.charge_energy(self._energy, self._budget, mp["charging"], mp["charge_left"],
                                              self.missions.charge_steps)
        self._charge_left, self._charges = mp["charge_left"], mp["charges"]
        self._steps += 1
        self._path += moved.long()
        self._bumps += bump.long()
        self._revisits += revisit.long()
        self._n_visited += new_cell.long()
        if self.n_dynamic:
            self._move_dynamic()
        self._sense(ar)
        self._update_t_marks(ar)
        if self._track_home:  # [missions] relax the home field where new known-free cells appeared
            free_now = self._known == FREE
            self._home_dist = missions.update_home_distance(self._home_dist, self._home_free, free_now, self._base)
            self._home_free = free_now

        p = self._energy / self._budget
        gdist_prev = self._gdist.clone()
        if self._needs_guide:
            self._guide_now, self._gdist = self._guide()
        full = self._n_visited >= self._n_free
        at_base = (self._pos == self._base).all(-1)
        empty = self._energy <= 0
        parts = reward_terms(
            self.reward_cfg, new_cell=new_cell, revisit=revisit, bump=bump, step_count=self._steps.float(),
            path_length=self._path, p_battery=p, p_battery_prev=p_prev, full_coverage=full,
            at_base=at_base, battery_empty=empty, guide_dist_prev=gdist_prev, guide_dist=self._gdist,
        )
        # [missions] success, stranding and the end of the episode (permqn.missions.mission_end)
        terminated, _success, self._stranded = missions.mission_end(
            full, at_base, empty, mp["end_dock"], self._charges, self._charge_left, self.missions)
        truncated = (self._steps >= self._max_steps) & ~terminated
        out = self._observe(new_cell=new_cell, bump=bump)
        for key in REWARD_PART_KEYS:
            out[key] = parts[key].reshape(B, 1).float()
        out["reward"] = parts["reward"].reshape(B, 1).float()
        out.update(
            terminated=terminated.reshape(B, 1), truncated=truncated.reshape(B, 1),
            done=(terminated | truncated).reshape(B, 1),
        )
        return self._wrap(out)

    def _dynamic_at(self, r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        if not self.n_dynamic:
            return torch.zeros_like(r, dtype=torch.bool)
        return ((self._dyn[..., 0] == r[:, None]) & (self._dyn[..., 1] == c[:, None])).any(-1)

    def _move_dynamic(self) -> None:
        """Random-walk every dynamic obstacle one cell, never onto obstacles, the robot or the base."""
        B, K = self.B, self.n_dynamic
        d = torch.randint(0, 5, (B, K), generator=self._gen, device=self.device)
        moves = torch.cat([self._moves, torch.zeros(1, 2, dtype=torch.long, device=self.device)])
        prop = self._dyn + moves[d]
        ok = (prop[..., 0] >= 0) & (prop[..., 0] < self.H) & (prop[..., 1] >= 0) & (prop[..., 1] < self.W)
        pr, pc = prop[..., 0].clamp(0, self.H - 1), prop[..., 1].clamp(0, self.W - 1)
        ar = torch.arange(B, device=self.device)[:, None]
        ok &= ~self._obstacle[ar, pr, pc]
        ok &= ~((pr == self._pos[:, None, 0]) & (pc == self._pos[:, None, 1]))
        ok &= ~((pr == self._base[:, None, 0]) & (pc == self._base[:, None, 1]))
        self._dyn = torch.where(ok[..., None], torch.stack([pr, pc], -1), self._dyn)

    def _set_known(self, b, r, c, code, mask) -> None:
        """Write cell codes where ``mask`` holds, keeping the pooled views in step (vectorized)."""
        old = self._known[b, r, c].long()
        # A visited cell stays visited (known free) whatever the sensor says later.
        change = mask & (old != code) & ~self._visited[b, r, c]
        self._known[b, r, c] = torch.where(change, code.to(torch.int8), self._known[b, r, c])
        w = change.float()
        for s, pool in self._pools.items():
            rs, cs = r // s, c // s
            # channel 0 = free count, 1 = obstacle count
            pool.index_put_((b, (old == OBSTACLE).long(), rs, cs), -w * (old != UNKNOWN).float(), accumulate=True)
            pool.index_put_((b, (code == OBSTACLE).long(), rs, cs), w, accumulate=True)

    def _set_visited(self, b, r, c, mask) -> None:
        old = self._known[b, r, c].long()
        self._visited[b, r, c] |= mask
        self._known[b, r, c] = torch.where(mask, torch.full_like(self._known[b, r, c], FREE), self._known[b, r, c])
        w = mask.float()
        for s, pool in self._pools.items():
            rs, cs = r // s, c // s
            pool.index_put_((b, (old == OBSTACLE).long(), rs, cs), -w * (old != UNKNOWN).float(), accumulate=True)
            pool.index_put_((b, torch.zeros_like(b), rs, cs), w, accumulate=True)
            pool.index_put_((b, torch.full_like(b, 2), rs, cs), w, accumulate=True)

    def _sense(self, idx: torch.Tensor) -> None:
        """Reveal up to ``sensor_range`` cells ahead of the robots ``idx``, stopping at an obstacle."""
        heading = self._heading[idx]
        step = self._moves[heading]
        alive = torch.ones(idx.numel(), dtype=torch.bool, device=self.device)
        for k in range(1, self.sensor_range + 1):  # loop over the range, not over robots or cells
            cell = self._pos[idx] + k * step
            ok = (cell[:, 0] >= 0) & (cell[:, 0] < self.H) & (cell[:, 1] >= 0) & (cell[:, 1] < self.W)
            alive &= ok
            r, c = cell[:, 0].clamp(0, self.H - 1), cell[:, 1].clamp(0, self.W - 1)
            blocked = self._obstacle[idx, r, c] | self._dynamic_at_idx(idx, r, c)
            code = torch.where(blocked, OBSTACLE, FREE)
            self._set_known(idx, r, c, code, alive)
            alive &= ~blocked

    def _dynamic_at_idx(self, idx, r, c) -> torch.Tensor:
        if not self.n_dynamic:
            return torch.zeros_like(r, dtype=torch.bool)
        dyn = self._dyn[idx]
        return ((dyn[..., 0] == r[:, None]) & (dyn[..., 1] == c[:, None])).any(-1)

    def _update_t_marks(self, idx: torch.Tensor) -> None:
        cov = self._n_visited[idx].float() / self._n_free[idx].clamp(min=1).float()
        for buf, level in ((self._t90, 0.9), (self._t99, 0.99)):
            hit = (buf[idx] < 0) & (cov >= level - 1e-9)
            buf[idx] = torch.where(hit, self._steps[idx], buf[idx])

    # ------------------------------------------------------------------------------------------
    # observation
    # ------------------------------------------------------------------------------------------

    def _observe(self, new_cell: torch.Tensor, bump: torch.Tensor) -> dict:
        B, dev = self.B, self.device
        ar = torch.arange(B, device=dev)
        r, c = self._pos[:, 0], self._pos[:, 1]
        p = (self._energy / self._budget).clamp(0, 1)
        nbr = self._pos[:, None, :] + self._moves[None]
        nin = (nbr[..., 0] >= 0) & (nbr[..., 0] < self.H) & (nbr[..., 1] >= 0) & (nbr[..., 1] < self.W)
        nr, nc = nbr[..., 0].clamp(0, self.H - 1), nbr[..., 1].clamp(0, self.W - 1)
        ncode = self._known[ar[:, None], nr, nc]
        nvis = self._visited[ar[:, None], nr, nc]
        free_unvisited = nin & (ncode == FREE) & ~nvis
        cell = r * self.W + c
        if self.state_encoding == "position":
            state = cell
        else:
            closed = ~nin | nvis | (ncode == OBSTACLE)
            bits = (closed.long() * torch.tensor([1, 2, 4, 8], device=dev)).sum(-1)
            state = cell * 16 + bits
        out = {
            "observation": self._observation(p),
            "position": self._pos.clone(),
            "state": state,
            "battery": p.reshape(B, 1),
            "energy": self._energy.reshape(B, 1).clone(),
            "base": self._base.clone(),
            "coverage": (self._n_visited.float() / self._n_free.clamp(min=1).float()).reshape(B, 1),
            "free_unvisited": free_unvisited,
            "new_cell": new_cell.reshape(B, 1),
            "bump": bump.reshape(B, 1),
            "energy_used": (1 - p).reshape(B, 1),
            "at_base": (self._pos == self._base).all(-1).reshape(B, 1),
            "step_count": self._steps.reshape(B, 1).clone(),
            "path_length": self._path.reshape(B, 1).clone(),
            "bumps": self._bumps.reshape(B, 1).clone(),
            "revisits": self._revisits.reshape(B, 1).clone(),
            "n_visited": self._n_visited.reshape(B, 1).clone(),
            "n_free": self._n_free.reshape(B, 1).clone(),
            "t90": self._t90.reshape(B, 1).clone(),
            "t99": self._t99.reshape(B, 1).clone(),
        }
        if self.include_known_map:
            out["known_map"] = self.known_map()
        if self.missions.active:  # [missions]
            out["stranded"] = self._stranded.reshape(B, 1).clone()
            out["charges"] = self._charges.reshape(B, 1).clone()
            out["charging"] = self._charge_left.reshape(B, 1).clone()
        if self._track_home:
            out["home_distance"] = missions.distance_at(self._home_dist, self._pos).reshape(B, 1)
        return out

    def guide_moves(self) -> torch.Tensor:
        """Bool ``[B, 4]``: the moves that start a shortest known path to the nearest target (see
        :meth:`_guide`, which also gives the distance)."""
        return self._guide()[0]

    def _guide(self, check_every: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
        """``(moves, dist)``: bool ``[B, 4]``, the moves (up, down, left, right) that start a shortest
        path, over cells not known to be obstacles, from the robot to its nearest *target* (an unknown
        cell or a known-free cell not yet visited), and long ``[B]``, the length of that path (1 = a
        neighbour is a target). All False and 0 when no target is reachable (the map is covered).

        A breadth-first wavefront grown from all targets at once, batched over the robots: each
        iteration dilates the reached set by one cell (4-neighbourhood) within the passable cells,
        and a robot's moves are fixed at the first iteration that reaches one of its neighbours.
        The Python loop runs over wavefront depth (up to the distance to the nearest target, usually
        a few cells), never over robots or cells; it stops when every robot is decided or the
        wavefront stops growing. It reads only what the robot knows, never the true map.

        Args:
            check_every: iterations between the (synchronising) checks for early stopping.
        """
        B, H, W, dev = self.B, self.H, self.W, self.device
        passable = self._known != OBSTACLE
        reached = passable & ((self._known == UNKNOWN) | ((self._known == FREE) & ~self._visited))
        nbr = self._pos[:, None, :] + self._moves[None]
        nin = (nbr[..., 0] >= 0) & (nbr[..., 0] < H) & (nbr[..., 1] >= 0) & (nbr[..., 1] < W)
        flat = nbr[..., 0].clamp(0, H - 1) * W + nbr[..., 1].clamp(0, W - 1)
        moves = torch.zeros(B, 4, dtype=torch.bool, device=dev)
        dist = torch.zeros(B, dtype=torch.long, device=dev)
        decided = torch.zeros(B, dtype=torch.bool, device=dev)
        prev_count = -1
        for it in range(H * W):
            hit = reached.view(B, -1).gather(1, flat) & nin
            new = hit.any(-1) & ~decided
            moves = torch.where(new[:, None], hit, moves)
            dist = torch.where(new, it + 1, dist)
            decided |= new
            if it % check_every == check_every - 1:
                count = int(reached.sum())
                if bool(decided.all()) or count == prev_count:
                    break
                prev_count = count
            grown = reached.clone()
            grown[:, 1:] |= reached[:, :-1]
            grown[:, :-1] |= reached[:, 1:]
            grown[:, :, 1:] |= reached[:, :, :-1]
            grown[:, :, :-1] |= reached[:, :, 1:]
            reached = grown & passable
        return moves, dist

    def known_map(self) -> torch.Tensor:
        """Cell codes ``[B, H, W]`` (int8) of what the robots have sensed (never the true map)."""
        return torch.where(self._visited, torch.full_like(self._known, VISITED), self._known)

    def _crop_index(self, center_r, center_c, n_rows, n_cols, half):
        """Row/col indices ``[B, L]`` of an ``L``-wide window centred on ``center`` and validity masks."""
        off = torch.arange(-half, half + 1, device=self.device)
        rows, cols = center_r[:, None] + off, center_c[:, None] + off
        rv = (rows >= 0) & (rows < n_rows)
        cv = (cols >= 0) & (cols < n_cols)
        return rows.clamp(0, n_rows - 1), cols.clamp(0, n_cols - 1), rv[:, :, None] & cv[:, None, :]

    def _observation(self, p: torch.Tensor) -> torch.Tensor:
        B, L, dev = self.B, self.obs_crop, self.device
        half = L // 2
        ar = torch.arange(B, device=dev)[:, None, None]
        r, c = self._pos[:, 0], self._pos[:, 1]
        br, bc = self._base[:, 0], self._base[:, 1]
        planes = []
        for s in self.obs_scales:
            if s == 1:
                # Raw codes with a one-cell border, for the frontier channel.
                rows, cols, valid = self._crop_index(r, c, self.H, self.W, half + 1)
                code = self._known[ar, rows[:, :, None], cols[:, None, :]].long()
                vis = self._visited[ar, rows[:, :, None], cols[:, None, :]] & valid
                code = torch.where(valid, code, OBSTACLE)
                code = torch.where(vis, FREE, code)
                free, obst, unk = code == FREE, code == OBSTACLE, code == UNKNOWN
                nb_unk = torch.zeros_like(unk)
                nb_unk[:, 1:-1, 1:-1] = unk[:, :-2, 1:-1] | unk[:, 2:, 1:-1] | unk[:, 1:-1, :-2] | unk[:, 1:-1, 2:]
                inner = (slice(None), slice(1, -1), slice(1, -1))
                off = torch.arange(-half, half + 1, device=dev)
                base_here = ((r[:, None] + off - br[:, None]) == 0)[:, :, None] & (
                    (c[:, None] + off - bc[:, None]) == 0
                )[:, None, :]
                planes += [free[inner], obst[inner], vis[inner], base_here, (free & nb_unk)[inner]]
                planes = [x.float() for x in planes]
            else:
                planes += self._pooled_view(s, r // s, c // s, centred=True)
        if self.obs_global:
            g = self._global_scale
            if g == 1:
                planes += self._pooled_view_raw_global()
            else:
                planes += self._pooled_view(g, None, None, centred=False)
        if self.obs_guide:
            guide = torch.zeros(B, L, L, device=dev)
            rows = torch.tensor([half - 1, half + 1, half, half], device=dev)
            cols = torch.tensor([half, half, half - 1, half + 1], device=dev)
            moves = self._guide_now if self._guide_now is not None else self.guide_moves()
            self._guide_now = None
            guide[:, rows, cols] = moves.float()
            planes.append(guide)
        if self.obs_home:  # [missions] known path home / battery capacity (1 = no known path)
            d = missions.distance_at(self._home_dist, self._pos).float()
            frac = torch.where(d < 0, 1.0, d / self._budget).clamp(0, 1)
            planes.append(frac[:, None, None].expand(B, L, L))
        planes.append(p[:, None, None].expand(B, L, L))
        frac = (self._steps.float() / self._max_steps.clamp(min=1).float()).clamp(0, 1)
        planes.append(frac[:, None, None].expand(B, L, L))
        obs = torch.stack(planes, 1)
        return (obs * 255).round_().to(torch.uint8)

    def _pooled_view(self, s: int, cr, cc, centred: bool) -> list:
        """Free/obstacle/visited fractions and base (and, for the global view, robot) indicators."""
        B, L, dev = self.B, self.obs_crop, self.device
        pool, area = self._pools[s], self._areas[s]
        Hs, Ws = pool.shape[-2:]
        if centred:
            rows, cols, valid = self._crop_index(cr, cc, Hs, Ws, L // 2)
        else:
            idx = torch.arange(L, device=dev)
            rows = idx.clamp(max=Hs - 1).expand(B, L)
            cols = idx.clamp(max=Ws - 1).expand(B, L)
            valid = ((idx < Hs)[:, None] & (idx < Ws)[None, :]).expand(B, L, L)
        # One flat gather per view: advanced indexing with a slice between the index tensors
        # (pool[ar, :, rows, cols]) takes a slow path, about 4x slower on CPU.
        flat = (rows[:, :, None] * Ws + cols[:, None, :]).reshape(B, 1, L * L)
        block = pool.flatten(2).gather(2, flat.expand(B, 3, L * L)).view(B, 3, L, L)
        a = area.flatten()[flat.view(B, L, L)]
        s2 = float(s * s)
        free = torch.where(valid, block[:, 0], 0.0) / s2
        obst = torch.where(valid, block[:, 1] + (s2 - a), s2) / s2
        vis = torch.where(valid, block[:, 2], 0.0) / s2
        rblk = rows[:, :, None].expand(B, L, L)
        cblk = cols[:, None, :].expand(B, L, L)
        base_here = valid & (rblk == (self._base[:, 0] // s)[:, None, None]) & (cblk == (self._base[:, 1] // s)[:, None, None])
        out = [free, obst, vis]
        if not centred:
            robot = valid & (rblk == (self._pos[:, 0] // s)[:, None, None]) & (cblk == (self._pos[:, 1] // s)[:, None, None])
            out.append(robot.float())
        out.append(base_here.float())
        return out

    def _pooled_view_raw_global(self) -> list:
        """Global view when the whole map fits in one ``L x L`` view at full resolution."""
        B, L, dev = self.B, self.obs_crop, self.device
        code = torch.full((B, L, L), OBSTACLE, dtype=torch.int8, device=dev)
        code[:, : self.H, : self.W] = self._known
        vis = torch.zeros(B, L, L, dtype=torch.bool, device=dev)
        vis[:, : self.H, : self.W] = self._visited
        ar = torch.arange(B, device=dev)
        robot = torch.zeros(B, L, L, device=dev)
        robot[ar, self._pos[:, 0], self._pos[:, 1]] = 1
        base = torch.zeros(B, L, L, device=dev)
        base[ar, self._base[:, 0], self._base[:, 1]] = 1
        return [((code == FREE) | vis).float(), (code == OBSTACLE).float(), vis.float(), robot, base]

    def _wrap(self, out: dict) -> TensorDict:
        td = TensorDict(out, batch_size=[self.B], device=self.device)
        if len(self.batch_size) == 0:
            td = td.squeeze(0)
        return td

    # ------------------------------------------------------------------------------------------
    # conveniences
    # ------------------------------------------------------------------------------------------

    @property
    def true_map(self) -> torch.Tensor:
        """The true obstacle maps ``[B, H, W]`` (for plots and tests; policies must not read it)."""
        return self._obstacle

    @property
    def coverable(self) -> torch.Tensor:
        """Coverable masks ``[B, H, W]``: the free component reachable from each base."""
        return self._coverable

    @property
    def base(self) -> torch.Tensor:
        """Base cells ``[B, 2]``."""
        return self._base


def _all_same(maps: torch.Tensor) -> bool:
    return bool((maps == maps[:1]).all())


def make_env(
    env_cfg,
    reward_cfg: Optional[RewardConfig] = None,
    *,
    seed: int = 0,
    device: Any = "cpu",
    batch_size: Optional[int] = None,
    **overrides,
) -> CoverageEnv:
    """Build a :class:`CoverageEnv` from an :class:`permqn.config.EnvConfig`.

    Args:
        env_cfg: the env group of the config (``map: random`` gives a :class:`RandomMaps` source).
        reward_cfg: the reward group.
        seed: env seed.
        device: torch device.
        batch_size: overrides ``env_cfg.batch_size`` (0 = unbatched).
        overrides: further :class:`CoverageEnv` keyword arguments.
    """
    bs = env_cfg.batch_size if batch_size is None else batch_size
    if env_cfg.map == "random":
        size = lambda v: tuple(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
        source = maps_lib.RandomMaps(size(env_cfg.random_height), size(env_cfg.random_width),
                                     size(env_cfg.obstacle_density))
    else:
        source = env_cfg.map
    kwargs = dict(
        batch_size=(bs,) if bs else (),
        start=env_cfg.start,
        energy_budget=env_cfg.energy_budget,
        sensor_range=env_cfg.sensor_range,
        return_to_base=env_cfg.return_to_base,
        seed=seed,
        device=device,
        budget_factor=env_cfg.budget_factor,
        max_steps=env_cfg.max_steps,
        reward=reward_cfg,
        high_cost_density=env_cfg.high_cost_density,
        high_cost=env_cfg.high_cost,
        dynamic_obstacles=env_cfg.dynamic_obstacles,
        state_encoding=env_cfg.state_encoding,
        obs_crop=env_cfg.obs_crop,
        obs_scales=tuple(env_cfg.obs_scales),
        obs_global=env_cfg.obs_global,
        obs_guide=env_cfg.obs_guide,
        dock=env_cfg.dock,
        recharge=env_cfg.recharge,
        charge_steps=env_cfg.charge_steps,
        obs_home=env_cfg.obs_home,
    )
    kwargs.update(overrides)
    return CoverageEnv(source, **kwargs)
