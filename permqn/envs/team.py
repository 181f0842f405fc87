"""Teams as a torchrl multi-agent env: :class:`TeamEnv`, thin glue over :class:`permqn.world.team.TeamWorld`.

torchrl's multi-agent conventions (as its VMAS and PettingZoo wrappers): batch size ``[B]`` (one row
per team), the per-robot keys in the group ``"agents"`` with the agent dimension ``K``
(``td["agents"]`` has batch size ``[B, K]``), the team's keys at the root. Per robot
(``("agents", KEY)``):

* ``observation`` -- uint8 ``[2, L, L]`` centred on the robot: its known map's cell codes (0-3,
  off-map as obstacle) and 255 where another robot stands;
* ``action`` -- long, 0-3 (up, down, left, right), and 4 (dock) with a mission's dock;
* ``action_mask`` -- bool ``[n_actions]``: moves onto the map, not into a known obstacle or
  another robot (dock: at the base); all True when nothing else is left;
* ``reward`` -- float ``[1]``: 1 when the robot's move added a cell to the team's coverage (a
  placeholder; a learned team policy brings its own);
* ``position``, ``base``, ``battery``, ``energy``, ``energy_used``, ``at_base``, ``out`` (its own
  episode has ended), ``step_count``, ``path_length``, ``bumps``, ``robot_blocks`` (moves
  another robot blocked), ``team_position`` (long ``[K, 2]``: every robot's cell, the same for
  all: the hook for a policy that looks at its team mates), with missions ``charging``, and with
  ``include_known_map`` ``known_map`` (int8 ``[H, W]``, for the planners).

At the root: ``done`` / ``terminated`` / ``truncated`` (bool ``[1]``, the team's episode:
:meth:`permqn.world.team.TeamWorld.outcome`), ``coverage`` (the union coverage), ``n_visited``,
``n_free``, ``shared`` (cells covered by more than one robot), ``makespan`` (-1 until covered) and
``team_step_count``. Robot positions are shared with every robot whatever ``comm_range`` (a team
knows where its members are); the known maps follow the communication rule.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from permqn.common import maps as maps_lib
from permqn.common.errors import InputError
from permqn.world import missions
from permqn.world.cells import ACTION_DELTAS, DOCK, OBSTACLE
from permqn.world.team import TeamWorld, check_robots

__all__ = ["TeamEnv", "ROBOT_KEYS", "TEAM_KEYS"]

#: The per-robot counters read off the world (key, world attribute).
_COUNTERS = (("step_count", "steps"), ("path_length", "path"), ("bumps", "bumps"))
#: Every per-robot key of a step besides the observation and the action.
ROBOT_KEYS = ("position", "base", "battery", "energy", "energy_used", "at_base", "out", "action_mask",
              "step_count", "path_length", "bumps", "robot_blocks", "team_position")
#: Every team key of a step besides done, terminated and truncated.
TEAM_KEYS = ("coverage", "n_visited", "n_free", "shared", "makespan", "team_step_count")


class TeamEnv(EnvBase):
    """B teams of K robots covering one map per team (docs/teams.md).

    Args:
        map_source: a map file, a bool array (``[H, W]`` or ``[B, H, W]``, True = obstacle) or a
            :class:`permqn.common.maps.RandomMaps` (a fresh map per team episode).
        robots: robots per team K (1 .. 64).
        batch_size: ``(B,)``, the number of teams.
        start: robot 0's base for every team (``None``: seeded random); the others start on the
            nearest free cells (:func:`permqn.world.team.team_bases`).
        energy_budget, budget_factor, max_steps, sensor_range, return_to_base, dock, recharge,
            charge_steps: as :class:`permqn.envs.coverage.CoverageEnv`, per robot.
        comm_range: ``None`` = full communication, else the Chebyshev range of map merging.
        dynamic_obstacles: randomly walking obstacles (one robot per team only).
        obs_crop: side ``L`` of the observation (odd, >= 3).
        include_known_map: add ``("agents", "known_map")``.
        seed: seed of the env's generators (the same streams as a CoverageEnv's).
        device: torch device.
        map_name: name in error messages for an array source.
    """

    def __init__(self, map_source: Any, *, robots: int = 2, batch_size: Sequence[int] = (1,),
                 start: Optional[Sequence[int]] = None, energy_budget: Optional[float] = None,
                 budget_factor: float = 3.0, max_steps: Optional[int] = None, sensor_range: int = 1,
                 return_to_base: bool = False, dock: bool = False, recharge: int = 0, charge_steps: int = 1,
                 comm_range: Optional[int] = None, obs_crop: int = 11, include_known_map: bool = False,
                 dynamic_obstacles: int = 0,
                 seed: Optional[int] = None, device: Any = None, map_name: Optional[str] = None):
        K = check_robots(robots)
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1:
            raise InputError("batch_size", f"must be (B,), the number of teams, got {tuple(batch_size)}")
        if not (isinstance(obs_crop, int) and obs_crop >= 3 and obs_crop % 2 == 1):
            raise InputError("obs_crop", f"must be an odd number >= 3, got {obs_crop!r}")
        device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(device=device, batch_size=batch_size)
        self.B, self.K = int(batch_size[0]), K
        self.map_name = map_name or "array"
        self.random_maps, fixed, self.map_name = maps_lib.read_map_source(map_source, self.B, self.map_name)
        self._fixed = None
        if fixed is None:
            H, W = self.random_maps.max_shape
        else:
            for grid in fixed[:1] if bool((fixed == fixed[:1]).all()) else fixed:
                maps_lib.validate_map(grid.numpy(), self.map_name, start)
            H, W = fixed.shape[-2:]
            self._fixed = fixed.to(device).clone()
        self.H, self.W = int(H), int(W)
        start = None if start is None else (int(start[0]), int(start[1]))
        if start is not None and not (0 <= start[0] < self.H and 0 <= start[1] < self.W):
            raise InputError(self.map_name, f"start {start} is outside the {self.H}x{self.W} map")
        if self._fixed is not None:  # more robots than free cells: one line now, not at reset
            n_free = int(maps_lib.coverable_mask(self._fixed[0].cpu().numpy(), start).sum()) if start is not None \
                else None
            if n_free is not None and K > n_free:
                raise InputError("robots", f"{K} robots do not fit on the {n_free} free cells of {self.map_name}")
        rules = missions.MissionRules(bool(dock), bool(return_to_base), int(recharge), int(charge_steps))
        self.rules, self.dock, self.return_to_base = rules, rules.dock, rules.return_to_base
        self.team = TeamWorld(self.B, K, self.H, self.W, device=device, comm_range=comm_range,
                              sensor_range=int(sensor_range), start=start, budget_factor=budget_factor,
                              energy_budget=energy_budget, max_steps=max_steps, rules=rules,
                              dynamic_obstacles=int(dynamic_obstacles))
        self.world = self.team.world
        self.comm_range = comm_range
        self.obs_crop = int(obs_crop)
        self.include_known_map = bool(include_known_map)
        self.n_actions = rules.n_actions
        self._deltas = ACTION_DELTAS[: self.n_actions].to(device)
        r = self.obs_crop // 2
        self._off = torch.arange(-r, r + 1, device=device)
        self._cpu_gen = torch.Generator()
        self._gen = torch.Generator(device=device)
        self._returns = torch.zeros(self.B, K, device=device)
        self._make_specs()
        self.set_seed(0 if seed is None else int(seed))

    # ------------------------------------------------------------------------------------------
    # specs and seeding
    # ------------------------------------------------------------------------------------------

    def _make_specs(self) -> None:
        B, K, L, dev = self.B, self.K, self.obs_crop, self.device
        hw = max(self.H, self.W) - 1
        per = lambda *shape: (B, K, *shape)  # noqa: E731
        agents = {
            "observation": Bounded(0, 255, shape=per(2, L, L), dtype=torch.uint8, device=dev),
            "position": Bounded(0, hw, shape=per(2), dtype=torch.long, device=dev),
            "base": Bounded(0, hw, shape=per(2), dtype=torch.long, device=dev),
            "team_position": Bounded(0, hw, shape=per(K, 2), dtype=torch.long, device=dev),
            "battery": Bounded(0.0, 1.0, shape=per(1), dtype=torch.float32, device=dev),
            "energy": Unbounded(shape=per(1), dtype=torch.float32, device=dev),
            "energy_used": Bounded(0.0, 1.0, shape=per(1), dtype=torch.float32, device=dev),
            "at_base": Categorical(2, shape=per(1), dtype=torch.bool, device=dev),
            "out": Categorical(2, shape=per(1), dtype=torch.bool, device=dev),
            "action_mask": Categorical(2, shape=per(self.n_actions), dtype=torch.bool, device=dev),
            **{key: Unbounded(shape=per(1), dtype=torch.long, device=dev)
               for key in ("step_count", "path_length", "bumps", "robot_blocks")},
        }
        if self.rules.active:
            agents["charging"] = Unbounded(shape=per(1), dtype=torch.long, device=dev)
        if self.include_known_map:
            agents["known_map"] = Bounded(0, 3, shape=per(self.H, self.W), dtype=torch.int8, device=dev)
        team = {
            "coverage": Bounded(0.0, 1.0, shape=(B, 1), dtype=torch.float32, device=dev),
            **{key: Unbounded(shape=(B, 1), dtype=torch.long, device=dev)
               for key in ("n_visited", "n_free", "shared", "makespan", "team_step_count")},
        }
        self.observation_spec = Composite(agents=Composite(agents, shape=(B, K), device=dev), **team,
                                          shape=(B,), device=dev)
        self.action_spec = Composite(
            agents=Composite(action=Categorical(self.n_actions, shape=(B, K), dtype=torch.long, device=dev),
                             shape=(B, K), device=dev), shape=(B,), device=dev)
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(B, K, 1), dtype=torch.float32, device=dev), shape=(B, K),
                             device=dev), shape=(B,), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev),
            shape=(B,), device=dev)

    def _set_seed(self, seed: Optional[int]) -> None:
        seed = 0 if seed is None else int(seed)
        self._cpu_gen.manual_seed(seed)
        self._gen.manual_seed(seed + 1)
        self._np_rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------------------------------
    # reset and step
    # ------------------------------------------------------------------------------------------

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.B).to(self.device)
        teams = torch.arange(self.B, device=self.device) if mask is None else mask.nonzero().reshape(-1)
        if teams.numel():
            if self.random_maps is not None:
                grids, inside = self.random_maps.sample_with_inside(teams.numel(), self._cpu_gen)
                grids, inside = grids.to(self.device), inside.to(self.device)
            else:
                grids = self._fixed[teams]
                inside = torch.ones_like(grids)
            self.team.reset(teams, grids, inside, self.map_name, self._np_rng, self._cpu_gen,
                            cache=self.random_maps is None)
            self._returns[teams] = 0
        out = self._observe(torch.zeros(self.B, self.K, device=self.device))
        done = torch.zeros(self.B, 1, dtype=torch.bool, device=self.device)
        out.update(done=done, terminated=done.clone(), truncated=done.clone())
        out["agents"].pop("reward")
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.fast_step(tensordict.get(("agents", "action")))

    def fast_step(self, action: torch.Tensor, observation: bool = True) -> TensorDictBase:
        """One step from the actions ``[B, K]``, returning what ``env.step(td)["next"]`` holds,
        without torchrl's checks; with ``observation=False`` the ``observation`` and
        ``action_mask`` keys are left out (the planners read neither)."""
        ev = self.team.step(action.reshape(self.B, self.K), self._gen)
        reward = ev.team_new.float()
        self._returns += reward
        o = self.team.outcome()
        out = self._observe(reward, observation)
        out.update(terminated=o.terminated.reshape(self.B, 1), truncated=o.truncated.reshape(self.B, 1),
                   done=o.done.reshape(self.B, 1))
        return out

    def _observe(self, reward: torch.Tensor, observation: bool = True) -> TensorDict:
        tw, w, B, K = self.team, self.world, self.B, self.K
        pos = tw.pos
        one = lambda t: t.reshape(B, K, 1).clone()  # noqa: E731
        at_base = (w.pos == w.base).all(-1)
        agents = {
            "position": pos.clone(),
            "base": tw.base.clone(),
            "team_position": pos[:, None].expand(B, K, K, 2).clone(),
            "battery": one(w.battery()),
            "energy": one(w.energy),
            "energy_used": one(1 - w.battery()),
            "at_base": one(at_base),
            "out": one(tw.out),
            "robot_blocks": one(tw.robot_blocks),
            "reward": reward.reshape(B, K, 1),
            **{key: one(getattr(w, attr)) for key, attr in _COUNTERS},
        }
        if observation:
            agents["observation"] = self._crops()
            agents["action_mask"] = self.action_mask()
        if self.rules.active:
            agents["charging"] = one(w.charge_left)
        if self.include_known_map:
            agents["known_map"] = tw.known_map()
        n_free = w.n_free.view(B, K)[:, :1].clone()
        team = {
            "coverage": tw.coverage().reshape(B, 1),
            "n_visited": tw.team_n.reshape(B, 1).clone(),
            "n_free": n_free,
            "shared": tw.shared_cells().reshape(B, 1),
            "makespan": tw.makespan.reshape(B, 1).clone(),
            "team_step_count": (w.steps.view(B, K).amax(1) if K > 1 else w.steps).reshape(B, 1).clone(),
        }
        # every value is built here with the right shape and device: skip the validation
        return TensorDict._new_unsafe(
            {"agents": TensorDict._new_unsafe(agents, batch_size=torch.Size([B, K]), device=self.device), **team},
            batch_size=torch.Size([B]), device=self.device)

    # ------------------------------------------------------------------------------------------
    # read-outs
    # ------------------------------------------------------------------------------------------

    def _crops(self) -> torch.Tensor:
        """Uint8 ``[B, K, 2, L, L]``: each robot's known codes around it and the other robots."""
        tw, w, B, K, L = self.team, self.world, self.B, self.K, self.obs_crop
        r = L // 2
        pos = w.pos
        rows = pos[:, 0:1] + self._off
        cols = pos[:, 1:2] + self._off
        valid = ((rows >= 0) & (rows < self.H))[:, :, None] & ((cols >= 0) & (cols < self.W))[:, None, :]
        flat = (rows.clamp(0, self.H - 1) * self.W)[:, :, None] + cols.clamp(0, self.W - 1)[:, None, :]
        known, offset = tw.codes_flat()
        codes = known.take(flat + offset[:, None, None]).to(torch.uint8)
        codes = torch.where(valid, codes, torch.full_like(codes, OBSTACLE))
        mates = torch.zeros(B * K, L * L, dtype=torch.uint8, device=self.device)
        if K > 1:
            p = tw.pos
            rel = p[:, None, :, :] - p[:, :, None, :] + r  # [B, K (me), K (mate), 2]
            inside = ((rel >= 0) & (rel < L)).all(-1)
            inside &= ~torch.eye(K, dtype=torch.bool, device=self.device)
            at = (rel[..., 0] * L + rel[..., 1]).clamp(0, L * L - 1)
            m = mates.view(B, K, L * L)
            # (a mate outside the crop lands on a clamped pixel with 0: the maximum keeps a 255 there)
            m.scatter_reduce_(2, at, torch.where(inside, 255, 0).to(torch.uint8), reduce="amax")
        return torch.stack([codes.view(B * K, L, L), mates.view(B * K, L, L)], 1).view(B, K, 2, L, L)

    def action_mask(self) -> torch.Tensor:
        """Bool ``[B, K, n_actions]``: the moves onto the map, not into a cell the robot knows to
        be an obstacle nor another robot's; the dock at the base; all True where none is left."""
        tw, w, B, K = self.team, self.world, self.B, self.K
        target = w.pos[:, None, :] + self._deltas[None]
        ok = ((target >= 0) & (target < torch.tensor([self.H, self.W], device=self.device))).all(-1)
        t = torch.stack([target[..., 0].clamp(0, self.H - 1), target[..., 1].clamp(0, self.W - 1)], -1)
        known, offset = tw.codes_flat()
        ok &= known.take(offset[:, None] + t[..., 0] * self.W + t[..., 1]) != OBSTACLE
        if K > 1:
            tt = t.view(B, K, -1, 2)
            occupied = (tt[:, :, :, None, :] == tw.pos[:, None, None, :, :]).all(-1)  # [B, K, A, K]
            occupied &= ~torch.eye(K, dtype=torch.bool, device=self.device)[None, :, None, :]
            ok &= ~occupied.any(-1).view(B * K, -1)
        if self.dock:
            ok[:, DOCK] = (w.pos == w.base).all(-1)
        ok = torch.where(ok.any(-1, keepdim=True), ok, torch.ones_like(ok))
        return ok.view(B, K, -1)

    def returns(self) -> torch.Tensor:
        """Float ``[B, K]``: each robot's summed reward in the current episode."""
        return self._returns.clone()

    @property
    def true_map(self) -> torch.Tensor:
        """The true obstacle maps ``[B, H, W]`` (for plots and tests; policies must not read it)."""
        return self.world.obstacle.view(self.B, self.K, self.H, self.W)[:, 0]

    @property
    def coverable(self) -> torch.Tensor:
        return self.world.coverable.view(self.B, self.K, self.H, self.W)[:, 0]
