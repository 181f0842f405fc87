"""Teams of robots covering one map together: B teams of K robots on the batched world core.

:class:`TeamWorld` runs ``B`` teams of ``K`` robots (``1 <= K <= MAX_ROBOTS``) as one
:class:`permqn.world.core.World` of ``B * K`` rows (row ``b * K + k`` is robot ``k`` of team ``b``;
every row of a team holds the team's true map). Around each world step it adds two things:

* **Robot occupancy** (one rule): within a step the robots act in index order. A move into a cell
  occupied by another robot -- after the robots before it moved, before the robots after it --
  is a *blocked move*: it costs energy like a bump and leaves the robot in place, but the cell is
  not recorded as an obstacle. Swaps therefore cannot happen and two robots never share a cell.
  Another robot occludes a robot's sensor like an obstacle (the ray stops there) and, likewise,
  is never recorded: the cells of the other robots, and the cell that blocked a move, are marked
  as obstacles in the robot's row only for the world step and restored after it
  (knowledge included), so the world's own move, bump, cost and sensing code does the rest.
* **Shared knowledge**: with full communication (``comm_range=None``, the default) every robot's
  sensing and bumps reach the whole team after each step: all rows of a team hold one known map.
  With ``comm_range = r`` each robot keeps its own known map; after each step the robots are
  grouped into the connected components of the graph "Chebyshev distance ``<= r`` cells" (a
  relay through robots in range counts), and each group's maps are merged (a cell visited by a
  member is visited, else an obstacle known to a member is an obstacle, else a free cell known to
  a member is free). Discoveries thus reach another robot when the two meet, directly or via relays.
  Robots that stay in one group share only each step's news (the cells they touched); a group that
  gains a member merges its members' whole maps, which costs ``K * H * W`` per team.

On the CPU, with full communication and the world on its compiled kernels
(:func:`permqn.world.kernels.enabled_for`), a step is one compiled pass,
:func:`permqn.world.kernels.team_step`, on the team's one known map (:attr:`TeamWorld.team_known`,
``team_visited``, ``team_codes``), where the other robots are obstacles that are never recorded
(the same state, events and outcome as the torch operations, tested step by step); it leaves the
world's per-robot rows of the known map behind until :meth:`TeamWorld.sync_rows` (which a torch
step calls; :meth:`TeamWorld.known_map` and :meth:`TeamWorld.codes_flat` read whichever is
current). One map per team instead of K is what brings a team step to 0.74-0.82 times the
single-robot world's rate per robot (with its outcome; bench/team_throughput.py, docs/teams.md). Limited communication and other devices take the
torch operations.

Coverage is the team's: a row's ``n_visited`` is the number of cells visited by any robot of the
team (the true union, whatever the robot knows), so the world's ``full`` and its ``t90`` /
``t99`` marks are the team's. Each robot keeps its own battery, base, counters and mission state
(:mod:`permqn.world.missions`). A robot whose own episode has ended (battery empty, stranded,
docked for good, or, with a return to base, home after the team finished) is *out*: it stays in
its cell (still an obstacle to the others), its counters and battery stay frozen, and its actions
are ignored. The team's episode ends when every robot is out (:meth:`TeamWorld.outcome`): at the
latest when the union coverage is complete (and, with a mission, every robot is home or out).

Bases: robot 0's base is drawn as the world draws one (``start`` or a seeded cell of the largest
free component); robot ``k > 0`` starts on the ``k``-th nearest free cell to it (a breadth-first
search over the true free cells, :func:`permqn.world.search.shortest_path`, ties in action order),
so a team leaves from one depot. With ``K = 1`` every state tensor and every event is exactly the
world's (no mark, no merge, tested step by step).

Dynamic obstacles: a team has one set, robot 0's (an obstacle drawn on a team mate's base is
drawn again); the team's rows draw one random walk and an obstacle moves only where no robot of
the team and no base is (``World.team_size``). With full communication, a cell that two robots
sensed differently in one step (one saw the obstacle, one did not) becomes a known obstacle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from permqn.common.errors import InputError
from permqn.world import kernels, missions
from permqn.world.cells import ACTION_DELTAS, FREE, MOVES, OBSTACLE, UNKNOWN, VISITED
from permqn.world.core import World
from permqn.world.events import Events, Outcome
from permqn.world.search import shortest_path

__all__ = ["MAX_ROBOTS", "TeamEvents", "TeamOutcome", "TeamWorld", "team_bases", "comm_groups", "check_robots"]

#: The most robots of one team.
MAX_ROBOTS = 64

# shortest_path's tables (by cell code) for the base search: free cells pass; a FREE cell is a
# target, a cell already given to a robot is coded VISITED (passable, not a target).
_PASS_FREE = (False, True, False, True)
_FREE_TARGET = (False, True, False, False)


def check_robots(robots: int, option: str = "robots") -> int:
    """``robots`` as an int in ``[1, MAX_ROBOTS]``, else a one-line :class:`InputError` naming ``option``."""
    if isinstance(robots, bool) or not isinstance(robots, (int, np.integer)) or not 1 <= robots <= MAX_ROBOTS:
        raise InputError(option, f"must be an integer from 1 to {MAX_ROBOTS}, got {robots!r}")
    return int(robots)


def team_bases(free: np.ndarray, first: tuple[int, int], robots: int, map_name: str = "map") -> list[tuple[int, int]]:
    """The bases of a team: ``first``, then the ``robots - 1`` free cells nearest to it.

    Nearest by breadth-first search over the free cells of ``free`` (bool ``[H, W]``, True = free),
    from ``first``, neighbours in action order (:func:`permqn.world.search.shortest_path`).

    Raises:
        InputError: fewer free cells reachable from ``first`` than ``robots``.
    """
    H, W = free.shape
    codes = bytearray(np.where(free, FREE, OBSTACLE).astype(np.uint8).tobytes())
    start = first[0] * W + first[1]
    codes[start] = VISITED
    out = [tuple(first)]
    for _ in range(robots - 1):
        path = shortest_path(codes, H, W, start, _PASS_FREE, target=_FREE_TARGET)
        if not path:
            raise InputError("robots", f"{robots} robots do not fit on the free component of {map_name} "
                                       f"({len(out)} free cells)")
        codes[path[-1]] = VISITED
        out.append(divmod(path[-1], W))
    return out


def comm_groups(pos: torch.Tensor, comm_range: int) -> torch.Tensor:
    """Bool ``[B, K, K]``: robots ``i`` and ``j`` of a team are in one communication group.

    The groups are the connected components of "Chebyshev distance ``<= comm_range``" between the
    robots' cells ``pos`` (long ``[B, K, 2]``): a chain of robots in range relays (transitive
    closure by repeated squaring of the adjacency, ``ceil(log2 K)`` products)."""
    d = (pos[:, :, None, :] - pos[:, None, :, :]).abs().amax(-1)
    reach = (d <= comm_range).float()
    K = pos.shape[1]
    for _ in range(max(1, int(np.ceil(np.log2(max(K, 2)))))):
        reach = (reach @ reach).clamp_(max=1.0)
    return reach > 0


@dataclass
class TeamEvents:
    """What one team step did: the world's :class:`Events` of the ``B * K`` rows (a frozen robot's
    move, bump, new cell and cost are zeroed) and, bool ``[B, K]``, ``robot_blocked`` (a move
    blocked by another robot) and ``team_new`` (the robot's cell was new to the whole team)."""

    rows: Events
    robot_blocked: torch.Tensor
    team_new: torch.Tensor


@dataclass
class TeamOutcome:
    """Episode end of the teams (bool ``[B]``) and of each robot's own episode (``robots``, the
    world's :class:`Outcome` of the ``B * K`` rows). ``full``: the union coverage is complete;
    ``success``: full and every robot's own success (with a return to base: every robot home)."""

    full: torch.Tensor
    success: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    robots: Outcome

    @property
    def done(self) -> torch.Tensor:
        return self.terminated | self.truncated


class TeamWorld:
    """``teams`` teams of ``robots`` robots on one :class:`World` of ``teams * robots`` rows.

    Args:
        teams: number of teams B.
        robots: robots per team K (1 .. :data:`MAX_ROBOTS`).
        height, width: the (padded) grid.
        device: torch device of every state tensor.
        comm_range: ``None`` = full communication; else the Chebyshev distance in cells within
            which two robots merge their known maps (see the module docstring).
        **world_kwargs: the :class:`World` options (sensor range, budget, missions, ...).
    """

    def __init__(self, teams: int, robots: int, height: int, width: int, *, device, comm_range: Optional[int] = None,
                 **world_kwargs):
        K = check_robots(robots)
        B = int(teams)
        if comm_range is not None and (isinstance(comm_range, bool) or int(comm_range) < 0):
            raise InputError("comm_range", f"must be None or an integer >= 0, got {comm_range!r}")
        self.B, self.K, self.H, self.W, self.device = B, K, int(height), int(width), torch.device(device)
        self.comm_range = None if comm_range is None else int(comm_range)
        self.world = World(B * K, height, width, device=device, **world_kwargs)
        w = self.world
        w.team_size = K  # the team's rows share their moving obstacles
        z = lambda *shape, dtype=torch.long: torch.zeros(*shape, dtype=dtype, device=self.device)  # noqa: E731
        if K == 1:  # the world's own tensors are the team's (no copy per step)
            self.team_visited, self.team_n, self.team_steps = w.visited, w.n_visited, w.steps
            self.first_visitor = self.shared = None
        else:
            self.team_visited = z(B, self.H, self.W, dtype=torch.bool)  # the union coverage
            self.first_visitor = torch.full((B, self.H, self.W), -1, dtype=torch.int8, device=self.device)
            self.shared = z(B, self.H, self.W, dtype=torch.bool)  # covered by more than one robot
            self.shared_n = z(B)  # their count (a sum over the map every step would cost more than the step)
            self.team_n = z(B)
            self.team_steps = z(B)
        # With full communication the team's known map is one map; the compiled step keeps it here
        # (known codes, and the codes with VISITED; ``team_visited`` is its visited layer) and leaves
        # the world's rows behind, the torch operations keep it in every row of the team: which of
        # the two is current is tracked, and the other is brought up to date when it is needed
        # (sync_rows, _sync_maps).
        shared_map = K > 1 and self.comm_range is None
        self.team_known = z(B, self.H, self.W, dtype=torch.int8) if shared_map else None
        self.team_codes = z(B, self.H, self.W, dtype=torch.int8) if shared_map else None
        self.rows_current, self.maps_current = True, False
        self.makespan = torch.full((B,), -1, dtype=torch.long, device=self.device)
        self.out = z(B, K, dtype=torch.bool)
        self.robot_blocks = z(B, K)  # moves blocked by another robot, this episode
        self._robot_index = torch.arange(K, device=self.device).expand(B, K)
        self._row_team = torch.arange(B * K, device=self.device) // K
        self._deltas = (ACTION_DELTAS if w.rules.dock else MOVES).to(self.device)
        self._hw = torch.tensor([self.H, self.W], device=self.device)
        self._strides = torch.tensor([self.W, 1], device=self.device)
        self._outcome: Optional[TeamOutcome] = None
        self._groups = torch.ones(B, K, K, dtype=torch.bool, device=self.device)  # last step's groups
        self.fused_resolve = kernels.on(self.device)
        # The compiled team step (kernels.team_step) runs where the world steps fused and the rule is
        # compiled, with full communication: its numpy views of the team state, cached there.
        self.kernel_views: Optional[tuple] = None
        self._nobody = torch.zeros(B * K, dtype=torch.bool, device=self.device)  # "stranded" without a mission

    # ------------------------------------------------------------------------------------------
    # views
    # ------------------------------------------------------------------------------------------

    @property
    def pos(self) -> torch.Tensor:
        """Long ``[B, K, 2]``: the robots' cells (a view of the world's)."""
        return self.world.pos.view(self.B, self.K, 2)

    @property
    def base(self) -> torch.Tensor:
        return self.world.base.view(self.B, self.K, 2)

    def known_map(self) -> torch.Tensor:
        """Int8 ``[B, K, H, W]``: each robot's known map (cell codes, a copy; with full
        communication one map per team, the same for its K robots: then a copy of the team's map
        expanded over the robots, read-only)."""
        if not self.rows_current:
            return self.team_codes.clone()[:, None].expand(self.B, self.K, self.H, self.W)
        return self.world.known_map().view(self.B, self.K, self.H, self.W)

    def codes_flat(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(codes, offsets)``: the known maps' cell codes as one flat tensor and each robot's
        offset into it (long ``[B * K]``): the team's map where the compiled step keeps it, else
        the world's rows (for reads of a few cells around each robot without a copy)."""
        if not self.rows_current:
            return self.team_codes.view(-1), self._row_team * (self.H * self.W)
        return self.world.codes.view(-1), self.world.cell_offset

    def sync_rows(self) -> None:
        """Bring the world's rows of ``known`` / ``visited`` / ``codes`` up to date with the team's
        map (after compiled steps, which keep only the team's map)."""
        if self.rows_current:
            return
        w, shape = self.world, (self.B, self.K, self.H, self.W)
        w.known.view(shape).copy_(self.team_known[:, None].expand(shape))
        w.visited.view(shape).copy_(self.team_visited[:, None].expand(shape))
        w.codes.view(shape).copy_(self.team_codes[:, None].expand(shape))
        self.rows_current = True

    def _sync_maps(self) -> None:
        """Bring the team's map up to date with the world's rows (after torch steps or a reset)."""
        if self.maps_current:
            return
        w, shape = self.world, (self.B, self.K, self.H, self.W)
        self.team_known.copy_(w.known.view(shape)[:, 0])
        self.team_codes.copy_(w.codes.view(shape)[:, 0])
        self.maps_current = True

    def coverage(self) -> torch.Tensor:
        """Float ``[B]``: the team's union coverage."""
        n_free = self.world.n_free.view(self.B, self.K)[:, 0]
        return self.team_n.float() / n_free.clamp(min=1).float()

    def shared_cells(self) -> torch.Tensor:
        """Long ``[B]``: cells covered by more than one robot of the team (0 with one robot)."""
        if self.shared is None:
            return torch.zeros(self.B, dtype=torch.long, device=self.device)
        return self.shared_n.clone()

    def rows(self, teams: torch.Tensor) -> torch.Tensor:
        """The world rows of the robots of ``teams`` (long ``[n * K]``, team-major)."""
        return (teams[:, None] * self.K + torch.arange(self.K, device=teams.device)).reshape(-1)

    # ------------------------------------------------------------------------------------------
    # reset
    # ------------------------------------------------------------------------------------------

    def reset(self, teams: torch.Tensor, grids: torch.Tensor, inside: torch.Tensor, map_name: str,
              np_rng: np.random.Generator, cpu_gen: torch.Generator, cache: bool = False) -> tuple:
        """New episodes for ``teams`` on maps ``grids`` ``[n, H, W]``: the world's reset of their
        rows, the team's bases (:func:`team_bases`), the first sensing
        (:meth:`World.sense_after_reset`, whose result is returned) and the first merge."""
        w, K = self.world, self.K
        rows = self.rows(teams)
        g = grids.repeat_interleave(K, 0) if K > 1 else grids
        ins = inside.repeat_interleave(K, 0) if K > 1 else inside
        w.reset(rows, g, ins, map_name, np_rng, cpu_gen, cache=cache)
        if K > 1:
            self._place_team(teams, rows, grids, map_name, cpu_gen)
        sensed = w.sense_after_reset(rows)
        n = teams.numel()
        self.out[teams] = False
        self.robot_blocks[teams] = 0
        self.makespan[teams] = -1
        self._outcome = None
        if K == 1:
            return sensed
        self.team_steps[teams] = 0
        vis = w.visited[rows].view(n, K, self.H, self.W)
        self.team_visited[teams] = vis.any(1)
        fv = torch.full((n, self.H, self.W), -1, dtype=torch.int8, device=self.device)
        pos = w.pos[rows].view(n, K, 2)
        ar = torch.arange(n, device=self.device)[:, None].expand(n, K)
        fv[ar, pos[..., 0], pos[..., 1]] = self._robot_index[:n].to(torch.int8)
        self.first_visitor[teams] = fv
        self.shared[teams] = False
        self.shared_n[teams] = 0
        self.team_n[teams] = self.team_visited[teams].flatten(1).sum(1)
        same = (torch.ones(n, K, K, dtype=torch.bool, device=self.device) if self.comm_range is None
                else comm_groups(pos, self.comm_range))
        self._merge_groups(teams, same)
        self._groups[teams] = same
        self._team_counts(rows)
        if self.team_known is not None and self.maps_current:  # the new episodes' maps, from their rows
            lead = rows.view(n, K)[:, 0]
            self.team_known[teams] = w.known[lead]
            self.team_codes[teams] = w.codes[lead]
        return sensed

    def _place_team(self, teams: torch.Tensor, rows: torch.Tensor, grids: torch.Tensor, map_name: str,
                    cpu_gen: torch.Generator) -> None:
        """Move robots ``k > 0`` of each team from their drawn bases to robot 0's nearest free cells;
        give the team robot 0's moving obstacles."""
        w, K = self.world, self.K
        n = teams.numel()
        base0 = w.base[rows].view(n, K, 2)[:, 0].cpu().tolist()
        free = (~grids).cpu().numpy()
        new = torch.tensor([team_bases(free[i], tuple(base0[i]), K, map_name) for i in range(n)],
                           dtype=torch.long, device=self.device).view(n * K, 2)
        old = w.base[rows]
        r_in = w.inside[rows, old[:, 0], old[:, 1]]
        old_code = torch.where(r_in, UNKNOWN, OBSTACLE).to(torch.int8)
        w.known[rows, old[:, 0], old[:, 1]] = old_code
        w.codes[rows, old[:, 0], old[:, 1]] = old_code
        w.visited[rows, old[:, 0], old[:, 1]] = False
        w.base[rows] = new
        w.pos[rows] = new
        w.known[rows, new[:, 0], new[:, 1]] = FREE
        w.codes[rows, new[:, 0], new[:, 1]] = VISITED
        w.visited[rows, new[:, 0], new[:, 1]] = True
        lead = rows.view(n, K)[:, :1].expand(n, K).reshape(-1)
        w.coverable[rows] = w.coverable[lead]
        w.n_free[rows] = w.n_free[lead]
        if w.n_dynamic:  # one set of moving obstacles per team: robot 0's, none on a team base
            dyn = w.dyn[lead].view(n, K, -1, 2)[:, 0]
            bases = new.view(n, K, 2)
            for i in range(n):
                taken = {tuple(c) for c in bases[i].tolist()}
                cells = [tuple(c) for c in dyn[i].tolist()]
                if taken.isdisjoint(cells):
                    continue
                spare = [c for c in zip(*np.nonzero(free[i])) if tuple(c) not in taken]
                for j, c in enumerate(cells):
                    if c in taken:  # a seeded redraw among the free cells that are no base
                        pick = int(torch.randint(len(spare), (1,), generator=cpu_gen))
                        dyn[i, j] = torch.tensor(spare[pick])
            w.dyn[rows] = dyn.repeat_interleave(K, 0)

    # ------------------------------------------------------------------------------------------
    # step
    # ------------------------------------------------------------------------------------------

    def step(self, action: torch.Tensor, gen: Optional[torch.Generator] = None) -> TeamEvents:
        """One step of every team: ``action`` long ``[B, K]`` (or ``[B * K]``), robots in index order."""
        w, B, K = self.world, self.B, self.K
        action = action.reshape(B * K).to(self.device).long()
        if K == 1:  # exactly the world's step (nothing to resolve, nothing to merge)
            ev = w.step(action, gen)
            self._finish_step()
            no = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
            return TeamEvents(rows=ev, robot_blocked=no, team_new=ev.new_cell.view(B, 1))
        if self.comm_range is None and w.fused and self.fused_resolve:
            return self._fused_step(action)
        self.sync_rows()
        self.maps_current = False
        out = self.out.view(-1)
        action = action.masked_fill(out, 0)  # an out robot's action is ignored (made a marked bump)
        frozen = self._snapshot() if bool(out.any()) else None
        pos = w.pos.view(B, K, 2)
        if w.rules.dock:
            hold = missions.dock_phase(action, (w.pos == w.base).all(-1), w.charge_left, w.charges,
                                       w.n_visited >= w.n_free, w.rules, w.max_charges)["hold"]
        else:
            hold = torch.zeros_like(out)
        target = pos + self._deltas.index_select(0, action).view(B, K, 2)
        target = torch.where(hold.view(B, K, 1), pos, target)
        in_map = ((target >= 0) & (target < self._hw)).all(-1)
        tcl = torch.minimum(target.clamp(min=0), self._hw - 1)
        tflat = w.cell_offset.view(B, K) + (tcl * self._strides).sum(-1)
        wants = in_map & ~w.obstacle.view(-1).take(tflat) & ~hold.view(B, K) & ~self.out
        if w.n_dynamic:
            on_dyn = ((w.dyn[:, None, :, 0] == tcl.view(B * K, 1, 2)[..., 0:1])
                      & (w.dyn[:, None, :, 1] == tcl.view(B * K, 1, 2)[..., 1:2])).any(-1)
            wants &= ~on_dyn.view(B, K)
        cur, blocked = self._resolve(pos, tcl, wants)
        # The marks of each row: the cells of the other robots after the step within sensor range
        # (the farther ones cannot stop its ray) and, in the row's own slot, the cell that blocked
        # its move (or an out robot's target).
        marks = cur[:, None].expand(B, K, K, 2).clone()
        diag = torch.arange(K, device=self.device)
        marks[:, diag, diag] = tcl
        near = (cur[:, :, None, :] - cur[:, None, :, :]).abs().amax(-1) <= w.sensor_range
        near[:, diag, diag] = blocked | self.out
        mflat = (w.cell_offset.view(B, K, 1) + (marks * self._strides).sum(-1))[near]
        obst_f, known_f, codes_f = w.obstacle.view(-1), w.known.view(-1), w.codes.view(-1)
        saved = obst_f.take(mflat), known_f.take(mflat), codes_f.take(mflat)
        obst_f.put_(mflat, torch.ones_like(saved[0]))
        ev = w.step(action, gen)
        obst_f.put_(mflat, saved[0])
        known_f.put_(mflat, saved[1])
        codes_f.put_(mflat, saved[2])
        if frozen is not None:
            ev = self._freeze(frozen, ev, out)
        self.robot_blocks += blocked.long()
        team_new = self._cover(ev.moved.view(B, K))
        if self.comm_range is None:
            self._merge_touched(ev.touched.view(B, -1))
        else:
            # Members of a group that were together last step hold one map already: their new
            # cells suffice. A group that gained a member merges its whole maps.
            same = comm_groups(w.pos.view(B, K, 2), self.comm_range)
            met = (same & ~self._groups).flatten(1).any(1)
            self._merge_touched(ev.touched.view(B, -1), same)
            if bool(met.any()):
                teams = met.nonzero().reshape(-1)
                self._merge_groups(teams, same[teams])
            self._groups = same
        self.team_steps += 1
        self._team_counts(None)
        self._finish_step()
        return TeamEvents(rows=ev, robot_blocked=blocked, team_new=team_new)

    def _fused_step(self, action: torch.Tensor) -> TeamEvents:
        """:meth:`step` with full communication in one compiled pass over the cells the step touches
        (:func:`permqn.world.kernels.team_step`; the same state, events and outcome as the torch ops,
        tested): the torch ops' merge and marks cost ~100 small ops a step, ten times the world's."""
        self._sync_maps()
        ev, blocked, team_new, row_out, team_out = kernels.team_step(self, action)
        self.rows_current = False
        self._outcome = None
        if team_out is None:  # a mission: the world's own outcome decides the robots' ends
            self._finish_step()
        else:
            robots = Outcome(full=row_out[0], at_base=row_out[1], empty=row_out[2], success=row_out[0],
                             terminated=row_out[3], truncated=row_out[4], stranded=self._nobody)
            self._outcome = TeamOutcome(full=team_out[0], success=team_out[1], terminated=team_out[2],
                                        truncated=team_out[3], robots=robots)
        return TeamEvents(rows=ev, robot_blocked=blocked, team_new=team_new)

    def _resolve(self, pos: torch.Tensor, target: torch.Tensor, wants: torch.Tensor):
        """The occupancy rule: robots in index order; a move into a cell another robot holds at that
        moment is blocked. Returns the cells after the step ``[B, K, 2]`` and the blocked moves (on
        the CPU in one compiled pass, :func:`permqn.world.kernels.team_resolve`; else a loop over
        the K robots of torch ops batched over the teams)."""
        if self.fused_resolve:
            return kernels.team_resolve(pos, target, wants)
        cur = pos.clone()
        blocked = torch.zeros_like(wants)
        for k in range(self.K):  # a loop over robots of a team, vectorized over teams
            tk = target[:, k]
            occupied = (cur == tk[:, None]).all(-1)
            occupied[:, k] = False
            hit = occupied.any(1)
            blocked[:, k] = wants[:, k] & hit
            cur[:, k] = torch.where((wants[:, k] & ~hit)[:, None], tk, cur[:, k])
        return cur, blocked

    _FROZEN = ("heading", "energy", "steps", "path", "bumps", "revisits", "charges", "charge_left", "end_dock")

    def _snapshot(self) -> dict:
        return {k: getattr(self.world, k).clone() for k in self._FROZEN}

    def _freeze(self, frozen: dict, ev: Events, out: torch.Tensor) -> Events:
        """Out robots keep their pre-step counters and battery; their events are zeroed."""
        w = self.world
        for k, before in frozen.items():
            now = getattr(w, k)
            setattr(w, k, torch.where(out, before, now))
        return Events(moved=ev.moved & ~out, bump=ev.bump & ~out, new_cell=ev.new_cell & ~out,
                      revisit=ev.revisit & ~out, cost=torch.where(out, 0.0, ev.cost), p_prev=ev.p_prev,
                      touched=ev.touched, touched_old=ev.touched_old, touched_first=ev.touched_first)

    def _cover(self, moved: torch.Tensor) -> torch.Tensor:
        """Record the robots' cells in the union coverage, first visitors and shared cells;
        returns bool ``[B, K]``: the robot moved onto a cell new to the team."""
        B, K, W = self.B, self.K, self.W
        pos = self.world.pos.view(B, K, 2)
        flat = (torch.arange(B, device=self.device)[:, None] * (self.H * W) + pos[..., 0] * W + pos[..., 1])
        flat = flat[moved]
        who = self._robot_index[moved].to(torch.int8)
        tv, fv = self.team_visited.view(-1), self.first_visitor.view(-1)
        new = ~tv.take(flat)
        first = fv.take(flat)
        was = self.shared.view(-1).take(flat)
        now = was | ((first >= 0) & (first != who))
        self.shared.view(-1).put_(flat, now)
        gained = torch.zeros_like(moved)
        gained[moved] = now & ~was  # no two robots share a cell: each cell counts once
        self.shared_n += gained.sum(1)
        fv.put_(flat, torch.where(first < 0, who, first))
        tv.put_(flat, torch.ones_like(new))
        team_new = torch.zeros_like(moved)
        team_new[moved] = new
        self.team_n += team_new.sum(1)
        return team_new

    def _merge_touched(self, cells: torch.Tensor, groups: Optional[torch.Tensor] = None) -> None:
        """Share this step's news: every cell a robot touched this step (``cells`` ``[B, K * T]``,
        robot-major) takes, in the rows of every robot of the toucher's group (``groups`` bool
        ``[B, K, K]``, :func:`comm_groups`; ``None`` = the whole team), the code the group's robots
        that touched it give it: visited if one visited it, else the highest of their codes (an
        obstacle over free over unknown: only a moving obstacle seen by one and not by another can
        disagree). Robots that did not touch a cell have no say (theirs is the old code)."""
        w, B, K = self.world, self.B, self.K
        HW, n = self.H * self.W, cells.shape[1]
        T = n // K
        robot = torch.arange(K, device=self.device).repeat_interleave(T)
        known_v = w.known.view(B, K * HW).gather(1, cells + robot * HW)
        vis_v = w.visited.view(B, K * HW).gather(1, cells + robot * HW)
        same = cells[:, :, None] == cells[:, None, :]  # [B, n, n]: entries of one cell
        idx = cells[:, None, :].expand(B, K, n)
        if groups is None:
            k_m = torch.where(same, known_v[:, None, :], torch.full_like(known_v, -1)[:, None, :]).amax(-1)
            v_m = (same & vis_v[:, None, :]).any(-1)
            k_m = torch.where(v_m, torch.full_like(k_m, FREE), k_m)
            c_m = torch.where(v_m, torch.full_like(k_m, VISITED), k_m)
            for buf, v in ((w.known, k_m), (w.visited, v_m), (w.codes, c_m)):
                buf.view(B, K, HW).scatter_(2, idx, v[:, None, :].expand(B, K, n))
            return
        # Row j's value of entry e's cell: over the entries of that cell by robots of j's group
        # (every entry of one cell in one row gets the same value, so the scatter is well defined).
        reach = groups[:, robot, :].transpose(1, 2)  # [B, K (row j), n (entry)]: j in the toucher's group
        mask = same[:, None, :, :] & reach[:, :, None, :]  # [B, K, n (e), n (e')]
        any_ = mask.any(-1)
        k_m = torch.where(mask, known_v[:, None, None, :], torch.full_like(known_v, -1)[:, None, None, :]).amax(-1)
        v_m = (mask & vis_v[:, None, None, :]).any(-1)
        known_r, vis_r = w.known.view(B, K, HW), w.visited.view(B, K, HW)
        v_m |= vis_r.gather(2, idx)
        k_m = torch.where(any_, k_m, known_r.gather(2, idx))
        k_m = torch.where(v_m, torch.full_like(k_m, FREE), k_m)
        c_m = torch.where(v_m, torch.full_like(k_m, VISITED), k_m)
        for buf, v in ((w.known, k_m), (w.visited, v_m), (w.codes, c_m)):
            buf.view(B, K, HW).scatter_(2, idx, v)

    def _merge_groups(self, teams: torch.Tensor, same: torch.Tensor) -> None:
        """Merge the whole known maps of every communication group of ``teams`` (``same``: bool
        ``[n, K, K]``, :func:`comm_groups`)."""
        w, K = self.world, self.K
        n, HW = teams.numel(), self.H * self.W
        rows = self.rows(teams)
        known = w.known[rows].view(n, K, HW)
        vis = w.visited[rows].view(n, K, HW)
        s = same.float()
        any_of = lambda m: (s @ m.float()) > 0  # noqa: E731
        v = any_of(vis)
        obst = any_of(known == OBSTACLE)
        free = any_of(known == FREE)
        code = torch.where(v | (free & ~obst), FREE, torch.where(obst, OBSTACLE, UNKNOWN)).to(torch.int8)
        w.known[rows] = code.view(n * K, self.H, self.W)
        w.visited[rows] = v.view(n * K, self.H, self.W)
        w.codes[rows] = torch.where(v, torch.full_like(code, VISITED), code).view(n * K, self.H, self.W)

    def _team_counts(self, rows: Optional[torch.Tensor]) -> None:
        """Every row's ``n_visited`` is its team's union count; the t90/t99 marks follow it."""
        w, K = self.world, self.K
        if rows is None:
            w.n_visited.copy_(self.team_n.repeat_interleave(K))
            steps = self.team_steps.repeat_interleave(K)
            cov = w.n_visited.float() / w.n_free.clamp(min=1).float()
            for buf, level in ((w.t90, 0.9), (w.t99, 0.99)):
                torch.where((buf < 0) & (cov >= level - 1e-9), steps, buf, out=buf)
            return
        w.n_visited[rows] = self.team_n[self._row_team[rows]]
        cov = w.n_visited[rows].float() / w.n_free[rows].clamp(min=1).float()
        for buf in (w.t90, w.t99):
            buf[rows] = -1
        for buf, level in ((w.t90, 0.9), (w.t99, 0.99)):
            buf[rows] = torch.where(cov >= level - 1e-9, 0, -1)

    def _finish_step(self) -> None:
        """The step's outcome (cached for :meth:`outcome`), the robots now out and the makespan."""
        self._outcome = None
        o = self.outcome()
        full = o.full & (self.makespan < 0)
        self.makespan = torch.where(full, self.team_steps, self.makespan)
        self.out |= o.robots.terminated.view(self.B, self.K)

    def outcome(self) -> TeamOutcome:
        """The teams' episode end after the last step (robots' own ends: the world's outcome)."""
        if self._outcome is not None:
            return self._outcome
        w, B, K = self.world, self.B, self.K
        o = w.outcome()
        if K == 1:
            self._outcome = TeamOutcome(full=o.full, success=o.success, terminated=o.terminated,
                                        truncated=o.truncated, robots=o)
            return self._outcome
        term = (o.terminated.view(B, K) | self.out).all(1)
        full = self.team_n >= w.n_free.view(B, K)[:, 0]
        success = full & o.success.view(B, K).all(1)
        truncated = (self.team_steps >= w.max_steps.view(B, K).amax(1)) & ~term
        self._outcome = TeamOutcome(full=full, success=success, terminated=term, truncated=truncated, robots=o)
        return self._outcome
