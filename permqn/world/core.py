"""The world core: the batched state of B robots and its dynamics, with no TensorDict and no views.

:class:`World` holds, for B independent robots, the true maps, what each robot knows, where it is,
its energy and its counters, all as tensors of leading dimension B on one device. :meth:`World.step`
applies one action per robot as a fixed sequence of vectorized torch ops (no Python loop over robots
or cells, no host synchronisation) and returns the step's :class:`Events`; :meth:`World.reset` starts
new episodes for a subset of robots. The views (observation, guide, statistics) and the torchrl glue
(:class:`permqn.envs.coverage.CoverageEnv`) are built on top and read the state and the events.

Episode end is decided in one place, :meth:`World.outcome`; per-robot episode state is reset in one
place, :meth:`World._reset_state`. The energy missions (:mod:`permqn.world.missions`: the dock action
``DOCK = 4`` of :data:`permqn.world.cells.ACTION_NAMES`, charging, stranding) live in those two
methods and in :meth:`World.step`, behind ``rules``; with every mission option off the step does no
mission work at all.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import torch

from permqn.world import missions
from permqn.world import kernels
from permqn.world.cells import ACTION_DELTAS, FREE, MOVES, OBSTACLE, VISITED
from permqn.world.components import ComponentCache
from permqn.world.events import Events, Outcome

assert OBSTACLE == FREE + 1  # World._sense writes a sensed cell's code as FREE + blocked


class KernelConstants(NamedTuple):
    """The constants the compiled step (:func:`permqn.world.kernels.world_step`) reads besides the state.

    ``no_cost``: a ``[1, 1, 1]`` ones grid, the cost of a world without terrain cost; ``th90`` /
    ``th99``: the coverage thresholds of ``t90`` / ``t99``, as :meth:`World._update_t_marks` compares.
    """

    no_cost: torch.Tensor
    th90: np.float32
    th99: np.float32


class World:
    """Batched coverage world (docs/spec.md#world): dynamics, sensing and dynamic obstacles.

    Args:
        batch: number of robots B.
        height, width: the (padded) grid.
        device: torch device of every state tensor.
        sensor_range: cells revealed ahead of the robot, stopping at the first obstacle.
        dynamic_obstacles: number of obstacles moving by a seeded random walk (0 = off).
        start: fixed base cell, or ``None`` for a seeded random cell of the largest free component.
        budget_factor, energy_budget, max_steps: the energy budget (``energy_budget`` or
            ``budget_factor * n_free``) and the truncation horizon (``max_steps`` or twice the budget).
        high_cost_density, high_cost, terrain_cost: terrain costs (see :class:`permqn.envs.coverage.CoverageEnv`).
        return_to_base: success also needs the robot back at its base.
        rules: the energy-mission options (:class:`permqn.world.missions.MissionRules`; ``None`` = all off,
            the paper's task). Their ``return_to_base`` is or-ed with ``return_to_base``.
    """

    #: Batches up to this size on the CPU take the plain-Python paths of the views built on the world
    #: (the guide's per-robot search, the observation's row starts and pixels): a few Python steps
    #: instead of ~100 small torch ops, for single-robot evaluation on a big map. Same answers (tested).
    PYTHON_MAX_BATCH = 4

    def __init__(self, batch: int, height: int, width: int, *, device: torch.device, sensor_range: int = 1,
                 dynamic_obstacles: int = 0, start: Optional[tuple[int, int]] = None, budget_factor: float = 3.0,
                 energy_budget: Optional[float] = None, max_steps: Optional[int] = None,
                 high_cost_density: float = 0.0, high_cost: float = 3.0,
                 terrain_cost: Optional[torch.Tensor] = None, return_to_base: bool = False,
                 rules: Optional["missions.MissionRules"] = None):
        B, H, W = int(batch), int(height), int(width)
        self.B, self.H, self.W, self.device = B, H, W, device
        self.small_batch = B <= self.PYTHON_MAX_BATCH and torch.device(device).type == "cpu"
        self.sensor_range = int(sensor_range)
        self.n_dynamic = int(dynamic_obstacles)
        self.start = start
        # a number, or a (lo, hi) range drawn per episode (permqn.world.missions.draw_budget_factors)
        self.budget_factor = (tuple(float(f) for f in budget_factor) if isinstance(budget_factor, (tuple, list))
                              else float(budget_factor))
        self.fixed_budget = None if energy_budget is None else float(energy_budget)
        self.fixed_max_steps = max_steps
        self.high_cost_density = float(high_cost_density)
        self.high_cost = float(high_cost)
        rules = rules if rules is not None else missions.MissionRules()
        if return_to_base and not rules.return_to_base:
            rules = missions.MissionRules(rules.dock, True, rules.recharge, rules.charge_steps, rules.recharge_fraction)
        self.rules = rules
        self.return_to_base = rules.return_to_base
        self.moves = MOVES.to(device)
        self.action_deltas = ACTION_DELTAS.to(device)
        self.components = ComponentCache()

        z = lambda *shape, dtype=torch.long: torch.zeros(*shape, dtype=dtype, device=device)  # noqa: E731
        self.obstacle = z(B, H, W, dtype=torch.bool)
        self.inside = z(B, H, W, dtype=torch.bool)
        self.coverable = z(B, H, W, dtype=torch.bool)
        self.known = z(B, H, W, dtype=torch.int8)
        self.visited = z(B, H, W, dtype=torch.bool)
        # The known map's cell codes with VISITED (what known_map() returns), kept up to date by every
        # write to ``known`` / ``visited`` here; after editing those directly call sync_codes().
        self.codes = z(B, H, W, dtype=torch.int8)
        # Terrain cost is stored only when some cell costs more than 1 (else every action costs 1).
        self.varying_cost = terrain_cost is not None or self.high_cost_density > 0
        self.explicit_cost = None if terrain_cost is None else terrain_cost.to(device)
        self.cost = torch.ones(B, H, W, device=device) if self.varying_cost else None
        self.pos = z(B, 2)
        self.base = z(B, 2)
        self.heading = z(B)
        self.steps = z(B)
        self.path = z(B)
        self.bumps = z(B)
        self.revisits = z(B)
        self.n_visited = z(B)
        self.n_free = z(B)
        self.t90 = z(B)
        self.t99 = z(B)
        self.max_steps = z(B)
        self.energy = z(B, dtype=torch.float32)
        self.budget = torch.ones(B, device=device)
        self.dyn = z(B, max(self.n_dynamic, 0), 2)
        # Rows per team sharing their dynamic obstacles (permqn.world.team.TeamWorld sets it; 1 = every
        # row its own world): the rows of a team draw one random walk and move an obstacle only where
        # every row allows it.
        self.team_size = 1
        # Missions: charges started, charging steps left, and whether the last step was a dock
        # that ends the episode (permqn.world.missions.dock_phase).
        self.charges = z(B)
        self.charge_left = z(B)
        # each episode's charge limit (permqn.world.missions.draw_charge_limits; 0 = a return_to_base episode)
        self.max_charges = torch.full((B,), int(rules.recharge), dtype=torch.long, device=device)
        self.end_dock = z(B, dtype=torch.bool)
        self.batch_index = torch.arange(B, device=device)
        self.cell_offset = self.batch_index * (H * W)
        self._ones = torch.ones(B, device=device)
        self._nobody = torch.zeros(B, dtype=torch.bool, device=device)  # "stranded" without a mission
        self._hw = torch.tensor([H, W], device=device)
        self._hw_max = self._hw - 1
        self._strides = torch.tensor([W, 1], device=device)
        # The fused CPU kernels of the step (permqn.world.kernels): the same state and events in one pass.
        self.fused = kernels.enabled_for(device, dock=rules.dock, n_dynamic=self.n_dynamic)
        self.moves_np = MOVES.numpy().copy()  # the moves as numpy, for compiled code (kernels, rollouts)
        self.kernel_consts = KernelConstants(no_cost=torch.ones(1, 1, 1), th90=np.float32(0.9 - 1e-9),
                                             th99=np.float32(0.99 - 1e-9))
        self.kernel_views: Optional[tuple] = None  # the step kernel's numpy views of the state, cached there

    # ------------------------------------------------------------------------------------------
    # reset
    # ------------------------------------------------------------------------------------------

    def reset(self, idx: torch.Tensor, grids: torch.Tensor, inside: torch.Tensor, map_name: str,
              np_rng: np.random.Generator, cpu_gen: torch.Generator, cache: bool = False,
              labelled=None) -> None:
        """Start new episodes for the robots ``idx`` on obstacle maps ``grids`` ``[n, H, W]``.

        Bases are drawn with ``np_rng`` (one draw per robot, in order), terrain and dynamic obstacles
        with ``cpu_gen``. With ``cache`` the maps are ones that come back (fixed maps): their component
        labels are computed once and cached. ``labelled`` (a
        :class:`permqn.world.components.ChunkLabeller`) holds new maps' components labelled while
        they were drawn.
        """
        n = idx.numel()
        bases, cover, n_free = self.components.bases_and_coverable(grids, self.start, np_rng, map_name, cache,
                                                                    labelled)
        base_t = bases.to(self.device)
        cover_t = cover.to(self.device)
        rows = _row_writer(idx, self.B)
        rows(self.obstacle, grids)
        rows(self.inside, inside)
        rows(self.coverable, cover_t)
        n_free = n_free.to(self.device)
        self.n_free[idx] = n_free
        self.base[idx] = base_t
        self.pos[idx] = base_t
        budget = (torch.full((n,), self.fixed_budget, device=self.device) if self.fixed_budget is not None
                  else missions.draw_budget_factors(self.budget_factor, n, np_rng, self.device) * n_free.float())
        self.max_charges[idx] = missions.draw_charge_limits(self.rules, n, np_rng, self.device)
        self._reset_state(idx, budget)
        if self.explicit_cost is not None:
            self.cost[idx] = self.explicit_cost
        elif self.high_cost_density > 0:
            high = torch.rand(n, self.H, self.W, generator=cpu_gen).to(self.device) < self.high_cost_density
            self.cost[idx] = torch.where(high & ~grids, self.high_cost, 1.0)
        # Knowledge: off-map (padding) is known obstacle, the base is visited.
        known = (~inside).to(torch.int8) * OBSTACLE  # UNKNOWN = 0 inside
        bi = torch.arange(n, device=self.device)
        known[bi, base_t[:, 0], base_t[:, 1]] = FREE
        rows(self.known, known)
        codes = known.clone()
        codes[bi, base_t[:, 0], base_t[:, 1]] = VISITED
        rows(self.codes, codes)
        if n == self.B:
            self.visited.zero_()
        else:
            self.visited[idx] = False
        self.visited[idx, base_t[:, 0], base_t[:, 1]] = True
        self.n_visited[idx] = 1
        if self.n_dynamic:
            self.dyn[idx] = self._spawn_dynamic(grids, base_t, cpu_gen)

    def _reset_state(self, idx: torch.Tensor, budget: torch.Tensor) -> None:
        """Per-robot episode state and counters of a new episode (one place, for missions to extend)."""
        n = idx.numel()
        self.heading[idx] = 0
        for buf in (self.steps, self.path, self.bumps, self.revisits):
            buf[idx] = 0
        self.t90[idx] = -1
        self.t99[idx] = -1
        self.budget[idx] = budget
        self.energy[idx] = budget
        self.max_steps[idx] = (
            torch.full((n,), int(self.fixed_max_steps), dtype=torch.long, device=self.device)
            if self.fixed_max_steps is not None
            else missions.mission_max_steps((2 * budget).ceil().long(), self.rules, self.max_charges[idx])
        )
        # Missions: no charge used, not charging.
        self.charges[idx] = 0
        self.charge_left[idx] = 0
        self.end_dock[idx] = False

    def sense_after_reset(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sense from the new bases of ``idx``; returns the touched cells as :class:`Events` lists them."""
        cells, old = self._sense(idx, self.pos[idx], record=True)
        self._update_t_marks(idx)
        return cells, old, _first_occurrence(cells)

    def _spawn_dynamic(self, grids: torch.Tensor, base: torch.Tensor, cpu_gen: torch.Generator) -> torch.Tensor:
        n = grids.shape[0]
        weights = (~grids).flatten(1).float()
        weights[torch.arange(n), base[:, 0] * self.W + base[:, 1]] = 0
        weights = weights + 1e-12  # maps with fewer free cells than obstacles still sample
        flat = torch.multinomial(weights.cpu(), self.n_dynamic, replacement=True, generator=cpu_gen)
        flat = flat.to(self.device)
        return torch.stack([flat // self.W, flat % self.W], -1)

    # ------------------------------------------------------------------------------------------
    # step
    # ------------------------------------------------------------------------------------------

    def step(self, action: torch.Tensor, gen: Optional[torch.Generator] = None) -> Events:
        """Apply one action per robot (long ``[B]``): move or bump, visit, drain energy, sense.

        With the dock option (:mod:`permqn.world.missions`) a dock (action 4) and every charging step hold
        the robot still: no move, no bump, the heading kept; docking and charging at the base cost
        no energy and a charge refills the battery. ``gen`` drives the dynamic obstacles' random walk.
        Without those options, on the CPU, the step runs as one fused kernel (:mod:`permqn.world.kernels`)."""
        if self.fused:
            return kernels.world_step(self, action)
        p_prev = self.energy / self.budget
        dock = None
        if self.rules.dock:  # which robots hold still this step (a dock, or charging)
            dock = missions.dock_phase(action, (self.pos == self.base).all(-1), self.charge_left, self.charges,
                                       self.n_visited >= self.n_free, self.rules, self.max_charges)
            target = self.pos + self.action_deltas.index_select(0, action)
        else:
            target = self.pos + self.moves.index_select(0, action)
        in_map = ((target >= 0) & (target < self._hw)).all(-1)
        tcl = torch.minimum(target.clamp(min=0), self._hw_max)
        tflat = self.cell_offset + (tcl * self._strides).sum(-1)
        blocked = ~in_map | self.obstacle.view(-1).take(tflat)
        if self.n_dynamic:
            blocked |= self._dynamic_at(self.dyn, tcl[:, 0], tcl[:, 1])
        if dock is not None:  # a held robot's target is its own cell: neither a move nor a bump
            moved = ~blocked & ~dock["hold"]
            bump = blocked & ~dock["hold"]
        else:
            moved = ~blocked
            bump = blocked
        known_f, vis_f = self.known.view(-1), self.visited.view(-1)
        # Every write of the move lands on the target cell: after a move the robot's cell is the target,
        # after a bump its own cell is already visited (and known free), so it is unchanged.
        known_t, vis_t = known_f.take(tflat), vis_f.take(tflat)
        old_t = known_t.masked_fill(vis_t, VISITED)  # the touched cell's code before the step
        new_cell = moved & ~vis_t
        revisit = moved & vis_t
        # A bump reveals the blocking cell (when it is on the grid at all); a visited cell stays visited.
        reveal = bump & in_map & ~vis_t
        known_new = known_t.masked_fill(reveal, OBSTACLE).masked_fill(new_cell, FREE)
        known_f.put_(tflat, known_new)
        vis_new = vis_t | moved
        vis_f.put_(tflat, vis_new)
        self.codes.view(-1).put_(tflat, known_new.masked_fill(vis_new, VISITED))
        self.pos = torch.where(moved[:, None], tcl, self.pos)
        if dock is not None:  # a dock or a charging step keeps the heading
            self.heading.copy_(torch.where(dock["hold"], self.heading, action))
        else:
            self.heading.copy_(action)  # a copy: `action` is the caller's tensor
        if self.varying_cost:
            cost = torch.where(moved, self.cost.view(-1).take(tflat), self._ones)
        else:
            cost = self._ones
        if dock is not None:  # docking and charging at the base are free; a charge refills
            cost = torch.where(dock["free_step"], 0.0, cost)
            self.energy = (self.energy - cost).clamp_(min=0.0)
            self.energy = missions.charge_energy(self.energy, self.budget, dock["charging"], dock["charge_left"],
                                                 self.rules.charge_steps)
            self.charge_left, self.charges, self.end_dock = dock["charge_left"], dock["charges"], dock["end_dock"]
        else:
            self.energy = (self.energy - cost).clamp_(min=0.0)
        self.steps += 1
        self.path.add_(moved)
        self.bumps.add_(bump)
        self.revisits.add_(revisit)
        self.n_visited.add_(new_cell)
        if self.n_dynamic:
            self._move_dynamic(gen)
        cells, old = self._sense(None, self.pos, record=True)
        self._update_t_marks(None)
        # The robot's cell needs no entry: after a move it is the target cell, after a bump it was
        # already visited (unchanged).
        touched = torch.cat([tflat[:, None], cells], 1) - self.cell_offset[:, None]
        touched_old = torch.cat([old_t[:, None], old], 1)
        return Events(moved=moved, bump=bump, new_cell=new_cell, revisit=revisit, cost=cost, p_prev=p_prev,
                      touched=touched, touched_old=touched_old, touched_first=_first_occurrence(touched))

    def outcome(self) -> Outcome:
        """Episode end after a step, per robot: the one place termination is decided (with a
        mission, by :func:`permqn.world.missions.mission_end`: success, stranding, a dock at the base)."""
        if self.fused and not self.rules.active:  # the same five masks in one compiled pass
            full, at_base, empty, terminated, truncated = kernels.outcome(self)
            return Outcome(full=full, at_base=at_base, empty=empty, success=full, terminated=terminated,
                           truncated=truncated, stranded=self._nobody)
        full = self.n_visited >= self.n_free
        at_base = (self.pos == self.base).all(-1)
        empty = self.energy <= 0
        if self.rules.active:
            terminated, success, stranded = missions.mission_end(
                full, at_base, empty, self.end_dock, self.charges, self.charge_left, self.rules, self.max_charges)
        else:
            success = full
            terminated = success | empty
            stranded = self._nobody
        truncated = (self.steps >= self.max_steps) & ~terminated
        return Outcome(full=full, at_base=at_base, empty=empty, success=success, terminated=terminated,
                       truncated=truncated, stranded=stranded)

    def _dynamic_at(self, dyn: torch.Tensor, r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return ((dyn[..., 0] == r[:, None]) & (dyn[..., 1] == c[:, None])).any(-1)

    def _move_dynamic(self, gen: Optional[torch.Generator]) -> None:
        """Random-walk every dynamic obstacle one cell, never onto obstacles, the robot or the base."""
        B, K, T = self.B, self.n_dynamic, self.team_size
        d = torch.randint(0, 5, (B // T, K), generator=gen, device=self.device)
        if T > 1:
            d = d.repeat_interleave(T, 0)
        moves = torch.cat([self.moves, torch.zeros(1, 2, dtype=torch.long, device=self.device)])
        prop = self.dyn + moves[d]
        ok = (prop[..., 0] >= 0) & (prop[..., 0] < self.H) & (prop[..., 1] >= 0) & (prop[..., 1] < self.W)
        pr, pc = prop[..., 0].clamp(0, self.H - 1), prop[..., 1].clamp(0, self.W - 1)
        ok &= ~self.obstacle[self.batch_index[:, None], pr, pc]
        ok &= ~((pr == self.pos[:, None, 0]) & (pc == self.pos[:, None, 1]))
        ok &= ~((pr == self.base[:, None, 0]) & (pc == self.base[:, None, 1]))
        if T > 1:  # never onto any robot or base of the team
            ok = ok.view(B // T, T, K).all(1).repeat_interleave(T, 0)
        self.dyn = torch.where(ok[..., None], torch.stack([pr, pc], -1), self.dyn)

    def _sense(self, idx: Optional[torch.Tensor], pos: torch.Tensor, record: bool = False):
        """Reveal up to ``sensor_range`` cells ahead of the robots ``idx`` (``None`` = all; at ``pos``), stopping at an
        obstacle. Returns the flat sensed cells ``[n, R]`` (with the batch offset) and their old codes."""
        if idx is None:  # every robot
            step, offset, dyn = self.moves.index_select(0, self.heading), self.cell_offset, self.dyn
        else:
            step, offset, dyn = self.moves[self.heading[idx]], self.cell_offset[idx], self.dyn[idx]
        dyn = dyn if self.n_dynamic else None
        alive = None
        known_f, vis_f, codes_f = self.known.view(-1), self.visited.view(-1), self.codes.view(-1)
        cells, olds = [], []
        for k in range(1, self.sensor_range + 1):  # loop over the range, not over robots or cells
            cell = pos + k * step
            ok = ((cell >= 0) & (cell < self._hw)).all(-1)
            alive = ok if alive is None else alive & ok
            cell = torch.minimum(cell.clamp(min=0), self._hw_max)
            flat = offset + (cell * self._strides).sum(-1)
            blocked = self.obstacle.view(-1).take(flat)
            if dyn is not None:
                blocked |= self._dynamic_at(dyn, cell[:, 0], cell[:, 1])
            old = known_f.take(flat)
            vis = vis_f.take(flat)
            old_code = old.masked_fill(vis, VISITED)
            cells.append(flat)
            olds.append(old_code)
            code = blocked.to(torch.int8) + FREE  # OBSTACLE = FREE + 1
            write = alive & ~vis
            known_f.put_(flat, torch.where(write, code, old))
            codes_f.put_(flat, torch.where(write, code, old_code))
            alive &= ~blocked
        return torch.stack(cells, 1), torch.stack(olds, 1)

    def _update_t_marks(self, idx: Optional[torch.Tensor]) -> None:
        """Record the step of reaching 90 % and 99 % coverage, for the robots ``idx`` (``None`` = all)."""
        if idx is None:
            cov = self.n_visited.float() / self.n_free.clamp(min=1).float()
            for buf, level in ((self.t90, 0.9), (self.t99, 0.99)):
                torch.where((buf < 0) & (cov >= level - 1e-9), self.steps, buf, out=buf)
            return
        cov = self.n_visited[idx].float() / self.n_free[idx].clamp(min=1).float()
        steps = self.steps[idx]
        for buf, level in ((self.t90, 0.9), (self.t99, 0.99)):
            b = buf[idx]
            buf[idx] = torch.where((b < 0) & (cov >= level - 1e-9), steps, b)

    # ------------------------------------------------------------------------------------------
    # read-outs
    # ------------------------------------------------------------------------------------------

    def known_map(self) -> torch.Tensor:
        """Cell codes ``[B, H, W]`` (int8) of what the robots have sensed (never the true map): a copy."""
        return self.codes.clone()

    def sync_codes(self) -> None:
        """Recompute :attr:`codes` from ``known`` and ``visited`` (after editing those directly)."""
        torch.where(self.visited, torch.full_like(self.known, VISITED), self.known, out=self.codes)

    def battery(self) -> torch.Tensor:
        """Battery fraction ``[B]`` in ``[0, 1]``."""
        return (self.energy / self.budget).clamp(0, 1)

    def coverage(self) -> torch.Tensor:
        return self.n_visited.float() / self.n_free.clamp(min=1).float()

    def tensors(self) -> list[torch.Tensor]:
        """Every state tensor (for memory accounting)."""
        return [v for v in vars(self).values() if isinstance(v, torch.Tensor)]


def _row_writer(idx: torch.Tensor, batch: int):
    """``write(buf, value)``: ``buf[idx] = value``, as a plain copy when ``idx`` is every robot (a reset
    of the whole batch; ``idx`` comes sorted and unique from ``arange`` or ``nonzero``)."""
    if idx.numel() == batch:
        return lambda buf, value: buf.copy_(value)

    def write(buf, value):
        buf[idx] = value
    return write


def _first_occurrence(cells: torch.Tensor) -> torch.Tensor:
    """Bool ``[B, K]``: True where ``cells[:, j]`` differs from every ``cells[:, i]``, ``i < j``."""
    first = torch.ones_like(cells, dtype=torch.bool)
    for j in range(1, cells.shape[1]):
        first[:, j] = ~(cells[:, :j] == cells[:, j : j + 1]).any(1)
    return first
