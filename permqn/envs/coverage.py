"""The coverage world as a torchrl ``EnvBase`` (docs/spec.md#world and docs/spec.md#python-api): thin glue over the world core.

``CoverageEnv`` steps B independent robots at once. The dynamics live in :class:`permqn.world.core.World`
(batched tensors, ``step(action) -> events``, no TensorDict), the network input in
:class:`permqn.world.observation.ObservationBuilder` (the module docstring there lists the channels),
the guide in :class:`permqn.world.guide.Guide`, the known path home in
:class:`permqn.world.missions.HomeDistance` and the rewards in :func:`permqn.paper.rewards.reward_terms`;
this module builds them from the user's arguments, writes the specs, and packs each step into a
TensorDict. Maps of different sizes in one batch are padded (top-left aligned) to a common ``H x W``
with out-of-map cells, which the robot knows as obstacles from the start.

Options: the episode's basics (batch, start, budget, sensor, return to base, seed, device) are the
constructor's arguments; everything else (observation, missions, terrain, rewards, ...) is an
:class:`EnvOptions`, given as ``options=`` or as keyword arguments of the same names. The constructor
estimates the world's memory first (:func:`permqn.common.maps.check_memory`, ``memory_limit_gb``) and
stops with a one-line InputError before allocating a world that would not fit.

Energy missions (:mod:`permqn.world.missions`, docs/missions.md): with ``dock`` the action space gains
action 4 (dock); with ``recharge`` the robot recharges at the base; with any mission option
(``dock``, ``recharge``, ``return_to_base``) every step also holds ``"stranded"``, ``"charges"``,
``"charging"`` and ``"home_distance"`` (the shortest known path home, ``-1`` for none).

The cell codes (``UNKNOWN``, ``FREE``, ``OBSTACLE``, ``VISITED``), ``ACTION_NAMES``, ``MOVES`` and
:func:`observation_channels` are re-exported here from :mod:`permqn.world`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
from dataclasses import dataclass, fields
from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from permqn.common import maps as maps_lib
from permqn.world import missions
from permqn.common.config import RewardConfig
from permqn.common.errors import InputError
from permqn.paper.rewards import check_config, reward_terms
from permqn.world.cells import (ACTION_NAMES, CELL_CODES, FREE, MOVES, NEIGHBOUR_BITS, OBSTACLE, UNKNOWN, VISITED,
                                neighbours)
from permqn.world.core import World
from permqn.world import kernels
from permqn.world.components import ChunkLabeller
from permqn.world.guide import Guide
from permqn.world.observation import ObservationBuilder, observation_channels, pool_from_scratch

__all__ = ["CoverageEnv", "EnvOptions", "make_env", "env_options", "observation_channels", "UNKNOWN", "FREE", "OBSTACLE", "VISITED",
           "CELL_CODES", "ACTION_NAMES", "MOVES", "REWARD_PART_KEYS", "STAT_KEYS"]

REWARD_PART_KEYS = ("r_coverage", "r_energy", "r_path", "r_penalty", "r_terminal", "r_shaping", "w1", "w2", "w3")
# the World attributes behind kernels.READOUT_STATS, in its order
_STAT_ATTRS = ("steps", "path", "bumps", "revisits", "n_visited", "n_free", "t90", "t99")
STAT_KEYS = (
    "step_count", "path_length", "bumps", "revisits", "n_visited", "n_free",
    "t90", "t99", "energy_used", "at_base",
)


@dataclass
class EnvOptions:
    """Every option of a :class:`CoverageEnv` beyond the episode's basics (typed, with defaults).

    ``CoverageEnv(MAP, options=EnvOptions(obs_crop=3))`` and ``CoverageEnv(MAP, obs_crop=3)`` build the
    same env: the keyword arguments of the constructor are these fields. :meth:`validate` checks the
    ranges (one-line :class:`~permqn.common.errors.InputError` naming the option).

    Args:
        budget_factor: energy budget = ``budget_factor * n_free`` when no ``energy_budget`` is given
            (default 3, as eval.py); a ``(lo, hi)`` pair draws a factor per episode (seeded;
            :func:`permqn.world.missions.draw_budget_factors`).
        max_steps: truncation horizon; ``None`` = twice the energy budget.
        reward: a :class:`permqn.common.config.RewardConfig` (``None``: its defaults).
        high_cost_density: fraction of free cells with terrain cost ``high_cost`` (0 = off).
        high_cost: energy drained by entering a high-cost cell; every other action costs 1.
        terrain_cost: explicit per-cell cost map ``[H, W]`` (overrides ``high_cost_density``).
        dynamic_obstacles: number of obstacles moving by a seeded random walk (0 = off).
        state_encoding: ``"position"`` (the paper's tabular state: cell index) or
            ``"position_neighbours"`` (cell index x 16 + a bit per neighbour that is visited or known
            obstacle).
        obs_crop: side ``L`` of each observation view (odd, >= 3).
        obs_scales: block sizes of the robot-centred views.
        obs_global: add the whole-map pooled view.
        obs_guide: add the ``guide`` channel (ours, off by default): the moves that start a shortest
            path over the known map to the nearest unknown or unvisited known-free cell.
        dock: add action 4, dock (:mod:`permqn.world.missions`; off = the paper's four actions).
        recharge: maximum number of charges at the base (0 = off; implies ``dock`` and
            ``return_to_base``).
        charge_steps: steps one charge lasts (the docking step included).
        recharge_fraction: with ``recharge``, the share of episodes that may charge; the others run
            ``return_to_base`` with the dock (drawn per episode, seeded:
            :func:`permqn.world.missions.draw_charge_limits`; 1 = all, no draw).
        obs_home: add the ``home_distance`` observation channel.
        obs_home_guide: add the ``home_guide`` channel and the ``home_spare`` plane, after the
            others (:meth:`permqn.world.missions.HomeDistance.moves`,
            :meth:`~permqn.world.missions.HomeDistance.spare`).
        home_spare_steps: steps of spare energy that fill the ``home_spare`` plane.
        obs_home_closer: with ``obs_home_guide``, add the ``home_closer`` plane (255 when the last
            move brought the robot one step closer to the base along its known path home): a
            one-step memory of having turned home, so a student can keep to its way home.
        include_known_map: add ``"known_map"`` (int8 ``[H, W]`` cell codes) to every step, for the
            classical baselines and plots (off by default: it costs ``H*W`` bytes per step).
        map_name: name used in error messages when the map source is an array.
        memory_limit_gb: the memory guard's limit (:func:`permqn.common.maps.check_memory`): the
            constructor stops with an InputError, before allocating, when the world's estimated
            memory is above it; ``None`` = half of the machine's memory.
    """

    budget_factor: Union[float, tuple] = 3.0
    max_steps: Optional[int] = None
    reward: Optional[RewardConfig] = None
    high_cost_density: float = 0.0
    high_cost: float = 3.0
    terrain_cost: Any = None
    dynamic_obstacles: int = 0
    state_encoding: str = "position"
    obs_crop: int = 11
    obs_scales: Sequence[int] = (1, 3, 9)
    obs_global: bool = True
    obs_guide: bool = False
    dock: bool = False
    recharge: int = 0
    charge_steps: int = 1
    recharge_fraction: float = 1.0
    obs_home: bool = False
    obs_home_guide: bool = False
    home_spare_steps: float = missions.HOME_SPARE_SCALE
    obs_home_closer: bool = False
    include_known_map: bool = False
    map_name: Optional[str] = None
    memory_limit_gb: Optional[float] = None

    @classmethod
    def from_kwargs(cls, options: Optional["EnvOptions"] = None, **kwargs) -> "EnvOptions":
        """``options`` (default: the defaults) with the fields named in ``kwargs`` replaced; an unknown
        name is a one-line InputError naming it and the closest option names."""
        names = [f.name for f in fields(cls)]
        for key in kwargs:
            if key not in names:
                close = difflib.get_close_matches(key, names, n=3)
                hint = f"; did you mean {', '.join(close)}?" if close else f"; the options are {', '.join(names)}"
                raise InputError(key, f"not an option of CoverageEnv{hint}")
        if options is not None and not isinstance(options, cls):
            raise InputError("options", f"must be an EnvOptions, got {type(options).__name__}")
        return dataclasses.replace(options if options is not None else cls(), **kwargs)

    def validate(self) -> "EnvOptions":
        """Check every option's range; returns ``self``.

        Raises:
            InputError: ``OPTION: must be ..., got VALUE`` (a ValueError too).
        """
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise InputError(name, f"must be {what}, got {getattr(self, name)!r}")

        bf = self.budget_factor
        pair = tuple(bf) if isinstance(bf, (tuple, list)) else (bf, bf)
        need(len(pair) == 2 and all(_is_number(x) for x in pair) and 0 < pair[0] <= pair[1], "budget_factor",
             "a number > 0 or a (lo, hi) pair with 0 < lo <= hi")
        need(self.max_steps is None or (_is_int(self.max_steps) and self.max_steps >= 1), "max_steps",
             "None or an integer >= 1")
        need(_is_number(self.high_cost_density) and 0 <= self.high_cost_density <= 1, "high_cost_density",
             "in [0, 1]")
        need(_is_number(self.high_cost) and self.high_cost > 0, "high_cost", "a number > 0")
        need(_is_int(self.dynamic_obstacles) and self.dynamic_obstacles >= 0, "dynamic_obstacles",
             "an integer >= 0")
        need(self.state_encoding in STATE_ENCODINGS, "state_encoding", f"one of {', '.join(STATE_ENCODINGS)}")
        need(_is_int(self.obs_crop) and self.obs_crop >= 3 and self.obs_crop % 2 == 1, "obs_crop",
             "an odd number >= 3")
        scales_ok = isinstance(self.obs_scales, (Sequence, np.ndarray)) and not isinstance(self.obs_scales, str)
        need(scales_ok and all(_is_int(s) and s >= 1 for s in self.obs_scales),
             "obs_scales", "a list of positive integers")
        need(_is_int(self.recharge) and self.recharge >= 0, "recharge", "an integer >= 0 (the maximum number of charges)")
        need(_is_int(self.charge_steps) and self.charge_steps >= 1, "charge_steps", "an integer >= 1")
        need(_is_number(self.recharge_fraction) and 0 <= self.recharge_fraction <= 1, "recharge_fraction", "in [0, 1]")
        need(_is_number(self.home_spare_steps) and self.home_spare_steps > 0, "home_spare_steps", "a number > 0")
        if self.obs_home_closer and not self.obs_home_guide:
            raise InputError("obs_home_closer", "needs obs_home_guide (it follows the home_guide and home_spare planes)")
        need(self.memory_limit_gb is None or (_is_number(self.memory_limit_gb) and self.memory_limit_gb > 0),
             "memory_limit_gb", "None or a number > 0")
        return self


#: The tabular state encodings of :attr:`EnvOptions.state_encoding`.
STATE_ENCODINGS = ("position", "position_neighbours")


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


class CoverageEnv(EnvBase):
    """Batched full-coverage exploration of an unknown grid (docs/spec.md#world).

    Args:
        map_source: a map file path, a bool array/tensor (``[H, W]`` or ``[B, H, W]``, True =
            obstacle) or a :class:`permqn.common.maps.RandomMaps` (a fresh map for every episode).
        batch_size: ``()`` for one unbatched robot or ``(B,)`` for B robots.
        start: base cell ``(row, col)`` for every robot; ``None`` = a seeded random cell of the
            largest free component, drawn anew each episode.
        energy_budget: energy units per episode; ``None`` = ``budget_factor * n_free``.
        sensor_range: cells revealed ahead of the robot, stopping at the first obstacle.
        return_to_base: success also needs the robot back at the base.
        seed: seed of the env's private generators.
        device: torch device of all state (``"cuda"`` works when available).
        options: an :class:`EnvOptions` (default: its defaults).
        **kwargs: fields of :class:`EnvOptions` (``obs_crop=3``, ``dock=True``, ...), replacing those of
            ``options``; an unknown name is an InputError naming the closest options.

    Raises:
        InputError: a bad option, map or start, or a world whose estimated memory is above
            ``memory_limit_gb`` (checked before anything is allocated).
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
        options: Optional[EnvOptions] = None,
        **kwargs: Any,
    ):
        opts = EnvOptions.from_kwargs(options, **kwargs).validate()
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise InputError("batch_size", f"must be () or (B,), got {tuple(batch_size)}")
        if not sensor_range >= 1:
            raise InputError("sensor_range", f"must be >= 1, got {sensor_range}")
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(device=device, batch_size=batch_size)
        self.options = opts
        self.B = int(batch_size[0]) if len(batch_size) else 1
        self._set_options(opts, energy_budget, sensor_range, return_to_base)
        fixed = self._read_map_source(map_source, start)
        maps_lib.check_memory(self.H, self.W, self.B, opts.memory_limit_gb, self.map_name)
        self._check_maps(fixed, start)
        self._build_world(device, opts.budget_factor, opts.terrain_cost)
        self._build_views()
        self._init_step_state(fixed)
        self._cpu_gen = torch.Generator()
        self._gen = torch.Generator(device=device)
        self._make_specs()
        self.set_seed(0 if seed is None else int(seed))
        self._initialised = False

    # ------------------------------------------------------------------------------------------
    # construction steps
    # ------------------------------------------------------------------------------------------

    def _set_options(self, opts: EnvOptions, energy_budget, sensor_range, return_to_base) -> None:
        """The options as the env's attributes (the mission rules resolved: recharge implies dock and
        return_to_base)."""
        self.sensor_range = int(sensor_range)
        self.fixed_budget = None if energy_budget is None else float(energy_budget)
        self.fixed_max_steps = opts.max_steps
        self.reward_cfg = opts.reward if opts.reward is not None else RewardConfig()
        self.high_cost_density = float(opts.high_cost_density)
        self.high_cost = float(opts.high_cost)
        self.n_dynamic = int(opts.dynamic_obstacles)
        self.state_encoding = opts.state_encoding
        self.obs_crop = int(opts.obs_crop)
        self.obs_scales = tuple(int(s) for s in opts.obs_scales)
        self.obs_global = bool(opts.obs_global)
        self.obs_guide = bool(opts.obs_guide)
        self.include_known_map = bool(opts.include_known_map)
        self.missions = missions.MissionRules(bool(opts.dock), bool(return_to_base), int(opts.recharge),
                                              int(opts.charge_steps), float(opts.recharge_fraction))
        self.return_to_base, self.dock = self.missions.return_to_base, self.missions.dock
        self.obs_home = bool(opts.obs_home)
        self.obs_home_guide = bool(opts.obs_home_guide)
        self.home_spare_steps = float(opts.home_spare_steps)
        self.obs_home_closer = bool(opts.obs_home_closer)
        self._track_home = self.obs_home or self.obs_home_guide or self.missions.active
        self._needs_guide = self.obs_guide or self.reward_cfg.guide_shaping > 0
        self.map_name = opts.map_name or "array"

    def _read_map_source(self, map_source: Any, start) -> Optional[torch.Tensor]:
        """``self.H``, ``self.W``, ``self.random_maps``, ``self.map_name`` and ``self.start`` from the
        map source; returns the fixed maps ``[B, H, W]`` (a view, nothing allocated per robot) or
        ``None`` for generated ones."""
        self.random_maps, fixed, self.map_name = maps_lib.read_map_source(map_source, self.B, self.map_name)
        H, W = self.random_maps.max_shape if fixed is None else fixed.shape[-2:]
        self.H, self.W = int(H), int(W)
        self.start = None if start is None else (int(start[0]), int(start[1]))
        self.n_states = self.H * self.W * (16 if self.state_encoding == "position_neighbours" else 1)
        return fixed

    def _check_maps(self, fixed: Optional[torch.Tensor], start) -> None:
        """Every fixed map can host an episode (once when all are the same) and the start is on the grid."""
        self._fixed_same = fixed is not None and _all_same(fixed)
        if fixed is not None:
            for grid in fixed[:1] if self._fixed_same else fixed:
                maps_lib.validate_map(grid.numpy(), self.map_name, start)
        if self.start is not None and not (0 <= self.start[0] < self.H and 0 <= self.start[1] < self.W):
            raise InputError(self.map_name, f"start {self.start} is outside the {self.H}x{self.W} map")

    def _build_world(self, device: torch.device, budget_factor, terrain_cost) -> None:
        """The batched world core (:class:`permqn.world.core.World`)."""
        if terrain_cost is not None:
            terrain_cost = torch.as_tensor(np.asarray(terrain_cost), dtype=torch.float32)
            if terrain_cost.shape[-2:] != (self.H, self.W):
                raise InputError("terrain_cost", f"must be [{self.H}, {self.W}], got {tuple(terrain_cost.shape)}")
        self._explicit_cost = terrain_cost
        self.world = World(
            self.B, self.H, self.W, device=device, sensor_range=self.sensor_range,
            dynamic_obstacles=self.n_dynamic, start=self.start, budget_factor=budget_factor,
            energy_budget=self.fixed_budget, max_steps=self.fixed_max_steps,
            high_cost_density=self.high_cost_density, high_cost=self.high_cost, terrain_cost=terrain_cost,
            return_to_base=self.return_to_base, rules=self.missions,
        )
        self.budget_factor = self.world.budget_factor  # a number or a (lo, hi) range, as the core holds it

    def _build_views(self) -> None:
        """The views on the world (observation, guide, home field and planes) and the reward path."""
        self.views = ObservationBuilder(self.world, self.obs_crop, self.obs_scales, self.obs_global, self.obs_guide,
                                        self.obs_home)
        self.guide = Guide(self.world)
        self.home = missions.HomeDistance(self.world) if self._track_home else None
        self.home_planes = (missions.HomePlanes(self.home, self.obs_crop, self.home_spare_steps, self.obs_home_closer)
                            if self.obs_home_guide else None)
        self.channel_names = list(self.views.channel_names) + (self.home_planes.names if self.home_planes else [])
        self.n_channels = len(self.channel_names)
        rc = self.reward_cfg
        self._mission_reward = self.missions.active and (rc.stranded_penalty > 0 or rc.dock_bonus > 0)
        self._home_shaping = self.home is not None and rc.home_shaping > 0
        check_config(rc)
        # The reward terms in one compiled pass where the kernels apply and no mission term is paid
        # (kernels.reward_terms: the same equations in float64, equal to float32 rounding).
        self._reward_consts = (kernels.reward_constants(rc) if kernels.on(self.device) and not self._mission_reward
                               and not self._home_shaping else None)
        self.fused_reward = True  # kernels.set_enabled switches it

    def _init_step_state(self, fixed: Optional[torch.Tensor]) -> None:
        """The glue's own per-step state: the fixed maps, the guide's and home shaping's potentials."""
        device = self.device
        self._deficit = torch.zeros(self.B, device=device)  # home_shaping's potential
        self._fixed = None if fixed is None else fixed.to(device).clone()
        self._gdist = torch.zeros(self.B, dtype=torch.long, device=device)  # distance to the nearest target
        self._guide_now: Optional[torch.Tensor] = None
        self._views_stale = False  # set by fast_step(observation=False)
        self._bits = torch.tensor(NEIGHBOUR_BITS, device=device)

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
        if self.missions.active:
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

    def _new_maps(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, Optional[ChunkLabeller]]:
        """Obstacle maps ``[n, H, W]`` for the envs ``idx`` being reset, with their in-map masks and,
        for generated maps with the fused kernels, their components labelled while they were drawn."""
        if self.random_maps is not None:
            n, threads, labeller = idx.numel(), torch.get_num_threads(), None
            if kernels.AVAILABLE and threads > 1 and n * self.H * self.W > maps_lib.SAMPLE_CHUNK_CELLS:
                # several chunks of cells: label each in a worker thread while the next is drawn
                labeller = ChunkLabeller(n, self.H, self.W, self.world.start, threads)
            try:
                grids, inside = self.random_maps.sample_with_inside(n, self._cpu_gen, on_chunk=labeller)
            except BaseException:
                if labeller is not None:
                    labeller.close()
                raise
            return grids.to(self.device), inside.to(self.device), labeller
        grids = self._fixed[idx]
        return grids, torch.ones_like(grids), None

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys() and self._initialised:
            mask = tensordict.get("_reset").reshape(self.B).to(self.device)
        idx = torch.arange(self.B, device=self.device) if mask is None else mask.nonzero().squeeze(-1)
        if idx.numel():
            self._reset_envs(idx)
        self._initialised = True
        if self._needs_guide:
            moves, dist = self.guide()
            self._gdist[idx] = dist[idx]
            self._guide_now = moves
        if self._home_shaping:
            self._deficit[idx] = missions.home_deficit(self.world.energy, self.home.distance())[idx]
        out = self._observe(new_cell=torch.ones(self.B, dtype=torch.bool, device=self.device),
                            bump=torch.zeros(self.B, dtype=torch.bool, device=self.device))
        zeros = torch.zeros(self.B, 1, device=self.device)
        for key in REWARD_PART_KEYS:
            out[key] = zeros
        done = torch.zeros(self.B, 1, dtype=torch.bool, device=self.device)
        out.update(done=done, terminated=done.clone(), truncated=done.clone())
        return self._wrap(out)

    def _reset_envs(self, idx: torch.Tensor) -> None:
        """Draw maps, bases, budgets, terrain and dynamic obstacles for the envs ``idx``; render views."""
        grids, inside, labelled = self._new_maps(idx)
        w = self.world
        w.reset(idx, grids, inside, self.map_name, self._np_rng, self._cpu_gen, cache=self.random_maps is None,
                labelled=labelled)
        self.views.reset(idx)
        base = (w.base[idx, 0] * self.W + w.base[idx, 1])[:, None]
        self.views.update(idx, base, torch.full_like(base, UNKNOWN), torch.ones_like(base, dtype=torch.bool))
        cells, old, first = w.sense_after_reset(idx)
        self.views.update(idx, cells - (idx * (self.H * self.W))[:, None], old, first)
        if self.home is not None:  # the home field from the base's first sensing
            self.home.reset(idx)
        if self.home_planes is not None:
            self.home_planes.reset(idx)
        if self.random_maps is not None and not bool(inside.all()):
            self.views.rebuild(idx)

    # ------------------------------------------------------------------------------------------
    # step
    # ------------------------------------------------------------------------------------------

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.fast_step(tensordict.get("action"))

    def fast_step(self, action: torch.Tensor, observation: bool = True, reward: bool = True) -> TensorDictBase:
        """One step from an action tensor, returning what ``env.step(td)["next"]`` holds, without
        torchrl's wrapping (spec checks, ``"next"`` nesting). With ``observation=False`` the
        ``"observation"`` key is left out and the views are not kept up to date (they are rebuilt from
        the world state the next time an observation is asked for): the single-robot evaluation of the
        classical baselines, which never read it, uses this. With ``reward=False`` the reward keys are
        left out (evaluation reads none)."""
        B, w = self.B, self.world
        action = action.reshape(B).to(self.device).long()
        charges_before = w.charges.clone() if self._mission_reward else None
        if self.home_planes is not None:
            self.home_planes.before_step()
        ev = w.step(action, self._gen)
        if self.home is not None:
            self.home.update(ev)
        if self.home_planes is not None:
            self.home_planes.after_step()
        if observation and not self._views_stale:
            self.views.update(None, ev.touched, ev.touched_old, ev.touched_first)
        else:
            self._views_stale = True
        gdist_prev = self._gdist
        if self._needs_guide and (reward or (observation and self.obs_guide)):
            self._guide_now, self._gdist = self.guide()
        end = w.outcome()
        out = self._observe(new_cell=ev.new_cell, bump=ev.bump, at_base=end.at_base, observation=observation,
                            stranded=end.stranded)
        out.update(
            terminated=end.terminated.reshape(B, 1), truncated=end.truncated.reshape(B, 1),
            done=(end.terminated | end.truncated).reshape(B, 1),
        )
        if not reward:
            return self._wrap(out)
        if self._reward_consts is not None and self.fused_reward:
            parts = kernels.reward_terms(
                self.reward_cfg, self._reward_consts, new_cell=ev.new_cell, revisit=ev.revisit, bump=ev.bump,
                steps=w.steps, path=w.path, p=w.energy / w.budget, p_prev=ev.p_prev, full=end.full,
                at_base=end.at_base, empty=end.empty, guide_dist_prev=gdist_prev, guide_dist=self._gdist)
            for k, key in enumerate(REWARD_PART_KEYS):
                out[key] = parts[k].view(B, 1)
            out["reward"] = parts[len(REWARD_PART_KEYS)].view(B, 1)
            return self._wrap(out)
        parts = reward_terms(
            self.reward_cfg, new_cell=ev.new_cell, revisit=ev.revisit, bump=ev.bump, step_count=w.steps.float(),
            path_length=w.path, p_battery=w.energy / w.budget, p_battery_prev=ev.p_prev,
            full_coverage=end.full, at_base=end.at_base, battery_empty=end.empty, guide_dist_prev=gdist_prev,
            guide_dist=self._gdist, **self._mission_terms(end, charges_before),
        )
        for key in REWARD_PART_KEYS:
            out[key] = parts[key].reshape(B, 1).float()
        out["reward"] = parts["reward"].reshape(B, 1).float()
        return self._wrap(out)

    def _mission_terms(self, end, charges_before) -> dict:
        """The mission inputs of :func:`permqn.paper.rewards.reward_terms` (none without mission rewards)."""
        out = {}
        if self._mission_reward:  # a dock at the base: an episode-ending dock or a charge started
            out.update(stranded=end.stranded, dock_home=self.world.end_dock | (self.world.charges > charges_before))
        if self._home_shaping:
            prev, self._deficit = self._deficit, missions.home_deficit(self.world.energy, self.home.distance())
            out.update(home_deficit_prev=prev, home_deficit=self._deficit)
        return out

    # ------------------------------------------------------------------------------------------
    # what a step returns
    # ------------------------------------------------------------------------------------------

    def _observe(self, new_cell: torch.Tensor, bump: torch.Tensor, at_base: Optional[torch.Tensor] = None,
                 observation: bool = True, stranded: Optional[torch.Tensor] = None) -> dict:
        B, w = self.B, self.world
        pos = w.pos
        one = lambda t: t.reshape(B, 1).clone()  # noqa: E731
        if w.fused:  # the same read-outs in one compiled pass (permqn.world.kernels)
            r = kernels.readouts(w, self.state_encoding != "position")
        else:
            p = w.battery()
            nr, nc, nin = neighbours(pos, self.H, self.W)
            flat = w.cell_offset[:, None] + nr * self.W + nc
            ncode = w.codes.view(-1).take(flat)  # VISITED for visited cells
            cell = pos[:, 0] * self.W + pos[:, 1]
            if self.state_encoding == "position":
                state = cell
            else:
                closed = ~nin | (ncode >= OBSTACLE)  # an obstacle or visited (OBSTACLE = 2, VISITED = 3)
                state = cell * 16 + (closed.long() * self._bits).sum(-1)
            r = {"position": pos.clone(), "state": state, "battery": p.reshape(B, 1), "energy": one(w.energy),
                 "base": w.base.clone(), "coverage": w.coverage().reshape(B, 1),
                 "free_unvisited": nin & (ncode == FREE), "energy_used": (1 - p).reshape(B, 1),
                 **{key: one(getattr(w, attr)) for key, attr in zip(kernels.READOUT_STATS, _STAT_ATTRS)}}
        guide_moves = None
        if self.obs_guide:
            guide_moves = self._guide_now if self._guide_now is not None else self.guide_moves()
            self._guide_now = None
        out = {}
        if observation:
            if self._views_stale:
                self.refresh_views()
            out["observation"] = self.views.observe(
                guide_moves, home=self.home.fraction() if self.obs_home else None)
            if self.obs_home_guide:
                out["observation"] = torch.cat([out["observation"], self.home_planes.planes()], 1)
        at_base = ((pos == w.base).all(-1) if at_base is None else at_base).reshape(B, 1)
        out.update({
            "position": r["position"], "state": r["state"], "battery": r["battery"], "energy": r["energy"],
            "base": r["base"], "coverage": r["coverage"], "free_unvisited": r["free_unvisited"],
            "new_cell": new_cell.reshape(B, 1), "bump": bump.reshape(B, 1), "energy_used": r["energy_used"],
            "at_base": at_base, **{key: r[key] for key in kernels.READOUT_STATS},
        })
        if self.include_known_map:
            out["known_map"] = self.known_map()
        if self.missions.active:  # stranded only at the step it happens (a reset is never stranded)
            out["stranded"] = (torch.zeros_like(new_cell) if stranded is None else stranded).reshape(B, 1)
            out["charges"] = one(w.charges)
            out["charging"] = one(w.charge_left)
        if self.home is not None:
            out["home_distance"] = self.home.distance().reshape(B, 1)
        return out

    def _wrap(self, out: dict) -> TensorDict:
        # Every value is built here with the right batch shape and device: skip the validation.
        td = TensorDict._new_unsafe(out, batch_size=torch.Size([self.B]), device=self.device)
        if len(self.batch_size) == 0:
            td = td.squeeze(0)
        return td

    # ------------------------------------------------------------------------------------------
    # conveniences
    # ------------------------------------------------------------------------------------------

    def guide_moves(self) -> torch.Tensor:
        """Bool ``[B, 4]``: the moves that start a shortest known path to the nearest target
        (:class:`permqn.world.guide.Guide`)."""
        return self.guide()[0]

    def _guide(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(moves, dist)`` of the guide (see :func:`permqn.world.search.nearest_target_moves`)."""
        return self.guide()

    def known_map(self) -> torch.Tensor:
        """Cell codes ``[B, H, W]`` (int8) of what the robots have sensed (never the true map)."""
        return self.world.known_map()

    def refresh_views(self) -> None:
        """Re-render the views (and the home field) from the world state (after editing the state
        tensors directly)."""
        self.world.sync_codes()
        self.views.rebuild(torch.arange(self.B, device=self.device))
        if self.home is not None:
            self.home.reset(torch.arange(self.B, device=self.device))
        self._views_stale = False

    @property
    def true_map(self) -> torch.Tensor:
        """The true obstacle maps ``[B, H, W]`` (for plots and tests; policies must not read it)."""
        return self.world.obstacle

    @property
    def coverable(self) -> torch.Tensor:
        """Coverable masks ``[B, H, W]``: the free component reachable from each base."""
        return self.world.coverable

    @property
    def base(self) -> torch.Tensor:
        """Base cells ``[B, 2]``."""
        return self.world.base

    # The world's state under the names tests and tools have used (views of the same tensors).
    _obstacle = property(lambda self: self.world.obstacle)
    _inside = property(lambda self: self.world.inside)
    _known = property(lambda self: self.world.known)
    _visited = property(lambda self: self.world.visited)
    _pos = property(lambda self: self.world.pos)
    _base = property(lambda self: self.world.base)
    _dyn = property(lambda self: self.world.dyn)
    _max_steps = property(lambda self: self.world.max_steps)
    _home_dist = property(lambda self: self.home.dist if self.home is not None else None)

    @property
    def _cost(self) -> torch.Tensor:
        w = self.world
        return w.cost if w.cost is not None else torch.ones((), device=self.device).expand(self.B, self.H, self.W)

    @property
    def _pools(self) -> dict:
        return self.views.pools()

    @staticmethod
    def _pool_from_scratch(known: torch.Tensor, visited: torch.Tensor, s: int) -> torch.Tensor:
        return pool_from_scratch(known, visited, s)

    def state_tensors(self) -> list:
        """Every tensor of the env's state (world and rendered views), for memory accounting."""
        return self.world.tensors() + [self.views.src, self.views.counts] + (
            [self._fixed] if self._fixed is not None else []) + ([self.home.dist] if self.home is not None else [])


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
    """Build a :class:`CoverageEnv` from an :class:`permqn.common.config.EnvConfig`.

    Args:
        env_cfg: the env group of the config (``map: random`` gives a :class:`RandomMaps` source).
        reward_cfg: the reward group.
        seed: env seed.
        device: torch device.
        batch_size: overrides ``env_cfg.batch_size`` (0 = unbatched).
        overrides: further :class:`CoverageEnv` keyword arguments (its basics or :class:`EnvOptions` fields).
    """
    bs = env_cfg.batch_size if batch_size is None else batch_size
    if env_cfg.map == "random":
        size = lambda v: tuple(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
        source = maps_lib.RandomMaps(size(env_cfg.random_height), size(env_cfg.random_width),
                                     size(env_cfg.obstacle_density), style=env_cfg.map_style)
        shape, name = source.max_shape, "env.random_height"
    else:
        # loaded here (not by the env) so that cell_size applies and the size is checked first
        source = maps_lib.load_map(env_cfg.map, env_cfg.cell_size)
        shape, name = source.shape, env_cfg.map
        overrides.setdefault("map_name", str(env_cfg.map))
    maps_lib.check_memory(shape[0], shape[1], bs, env_cfg.memory_limit_gb, name)  # naming the config key
    options = env_options(env_cfg, reward_cfg)
    basics = dict(batch_size=(bs,) if bs else (), start=env_cfg.start, energy_budget=env_cfg.energy_budget,
                  sensor_range=env_cfg.sensor_range, return_to_base=env_cfg.return_to_base, seed=seed, device=device)
    basics.update({key: overrides.pop(key) for key in list(overrides) if key in basics})
    return CoverageEnv(source, options=options, **basics, **overrides)


def env_options(env_cfg, reward_cfg: Optional[RewardConfig] = None) -> EnvOptions:
    """The :class:`EnvOptions` of an :class:`permqn.common.config.EnvConfig` (and a reward group)."""
    bf = env_cfg.budget_factor
    return EnvOptions(
        budget_factor=tuple(bf) if isinstance(bf, (list, tuple)) else bf,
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
        recharge_fraction=env_cfg.recharge_fraction,
        obs_home=env_cfg.obs_home,
        obs_home_guide=env_cfg.obs_home_guide,
        home_spare_steps=env_cfg.home_spare_steps,
        obs_home_closer=env_cfg.obs_home_closer,
        memory_limit_gb=env_cfg.memory_limit_gb,
    )
