"""Energy missions (docs/spec.md#missions): docking, recharging, stranding, and the known path home.

The rules are small, pure, batched tensor functions over the robots of a batch (leading
dimension ``B``, no Python loop over robots or cells), so they run unchanged on CPU and CUDA and
can be called by any world core. :class:`permqn.world.core.World` calls them from its step, its
:meth:`~permqn.world.core.World.outcome` and its episode reset; :class:`MissionRules` only holds the
options. :class:`HomeDistance` is the known path home as a view of a world, kept up to date from
each step's events (:class:`permqn.envs.coverage.CoverageEnv` builds it when a mission or ``obs_home`` asks). Every rule below that docs/spec.md#missions
leave open is ours and is written down in ``docs/missions.md``.

The rules, per step:

* **dock** (action ``DOCK = 4``, only with ``dock=True``): the robot does not move and nothing is
  sensed anew. At the base it ends a ``return_to_base`` (or plain) episode there (*returned*);
  with ``recharge`` it starts charging while charges are left, and ends the episode once they are
  used up. Docking at the base costs no energy. Anywhere else it is a wasted action: it costs a
  step and one energy unit, like a bump, and changes nothing.
* **charging** (``recharge = N > 0``): a charge lasts ``charge_steps`` steps, the docking step
  included; each refills ``budget / charge_steps`` (the last one tops it up to the budget) and
  costs a step but no energy; the robot stays at the base and ignores its actions. ``charges``
  counts the charges started (at most ``N``).
* **stranded**: with ``return_to_base`` or ``recharge``, a battery at 0 away from the base. The
  episode terminates at that step (it is counted once: nothing comes after a terminal step).
* **termination**: ``return_to_base`` as before (covered and home, or battery empty) plus a dock at
  the base. ``recharge``: covered and home, a dock at the base with no charge left, stranded, or an
  empty battery at the base with no charge left; an empty battery *at* the base with charges left
  does not end the episode (the robot can dock).
* **home distance**: the length of the shortest path from the robot to the base over cells the
  robot knows to be free (its own knowledge, never the true map), kept as a distance field from
  the base and updated by a local wavefront from the newly known free cells
  (:func:`relax_home_distance`): its cost is O(cells whose distance changes), not O(map).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from permqn.world.cells import DOCK, FREE, VISITED

__all__ = ["DOCK", "NO_PATH", "HOME_MARGIN", "HOME_SPARE_SCALE", "home_deficit", "draw_budget_factors", "MissionRules", "HomeDistance", "HomePlanes", "dock_phase", "charge_energy", "mission_end",
           "mission_max_steps", "draw_charge_limits", "coverage_per_charge", "relax_home_distance", "home_distance_field",
           "update_home_distance", "distance_at"]

#: Distance of a cell with no known path to the base (any value above H * W works).
NO_PATH = 1 << 30
#: Spare energy units kept beyond the known path home by the mission features (ours): the
#: ``home_spare`` plane and the ``home_shaping`` deficit are zero at ``E = d + HOME_MARGIN``.
HOME_MARGIN = 2
#: Steps of spare energy that fill the ``home_spare`` plane (ours): ``(E - d - HOME_MARGIN) / 64``
#: clipped to [0, 1]; a byte then resolves a quarter of a step near the point of no return,
#: which the battery plane (1/255 of the capacity) cannot on big maps.
HOME_SPARE_SCALE = 64.0


@dataclass(frozen=True)
class MissionRules:
    """Mission options of a world (all off = the paper's plain coverage task).

    Args:
        dock: add the dock action (``DOCK = 4``).
        return_to_base: success needs the robot back at the base.
        recharge: maximum number of charges (0 = off); implies ``dock`` and ``return_to_base``.
        charge_steps: steps one charge lasts (>= 1), the docking step included.
        recharge_fraction: with ``recharge``, the share of episodes that run the recharge mission
            (ours, for training on both missions in one batch): each new episode draws
            (:func:`draw_charge_limits`) whether its robot may charge (``recharge`` charges) or
            runs ``return_to_base`` with the dock (no charge: a dock at the base ends it). 1 = every
            episode recharges (the default, no draw).
    """

    dock: bool = False
    return_to_base: bool = False
    recharge: int = 0
    charge_steps: int = 1
    recharge_fraction: float = 1.0

    def __post_init__(self) -> None:
        if self.recharge < 0:
            raise ValueError(f"recharge must be >= 0 (the maximum number of charges), got {self.recharge}")
        if self.charge_steps < 1:
            raise ValueError(f"charge_steps must be >= 1, got {self.charge_steps}")
        if not 0.0 <= self.recharge_fraction <= 1.0:
            raise ValueError(f"recharge_fraction must be in [0, 1], got {self.recharge_fraction}")
        if self.recharge > 0:  # charging needs the dock, and a charging robot must come home
            object.__setattr__(self, "dock", True)
            object.__setattr__(self, "return_to_base", True)

    @property
    def n_actions(self) -> int:
        return 5 if self.dock else 4

    @property
    def active(self) -> bool:
        """Whether the mission keys (``stranded``, ``charges``, ...) are part of each step."""
        return self.dock or self.return_to_base or self.recharge > 0


def dock_phase(
    action: torch.Tensor,
    at_base: torch.Tensor,
    charge_left: torch.Tensor,
    charges: torch.Tensor,
    covered: torch.Tensor,
    rules: MissionRules,
    max_charges: "torch.Tensor | None" = None,
) -> dict:
    """What the dock and charging rules make of this step's actions, before the robots move.

    Args:
        action: long ``[B]``, this step's actions.
        at_base: bool ``[B]``, robots at their base (before the step).
        charge_left: long ``[B]``, charging steps still to go (0 = not charging).
        charges: long ``[B]``, charges started so far.
        covered: bool ``[B]``, every coverable cell visited.
        rules: the mission options.
        max_charges: long ``[B]``, each robot's charge limit (:func:`draw_charge_limits`; 0 = its
            episode is a ``return_to_base`` one); ``None`` = ``rules.recharge`` for every robot.

    Returns:
        ``hold`` (the robot does not move: a dock or a charging step), ``end_dock`` (a dock that
        ends the episode), ``charging`` (this step charges), ``free_step`` (this step costs no
        energy), ``charge_left`` and ``charges`` after the step.
    """
    no = torch.zeros_like(at_base)
    if not rules.dock:
        return dict(hold=no, end_dock=no, charging=no, free_step=no, charge_left=charge_left, charges=charges)
    busy = charge_left > 0  # charging from an earlier dock: the action is ignored
    dock = (action == DOCK) & ~busy
    docked = dock & at_base
    if rules.recharge > 0:
        limit = rules.recharge if max_charges is None else max_charges
        start = docked & (charges < limit) & ~covered
    else:
        start = no
    end_dock = docked & ~start
    charging = busy | start
    left = torch.where(start, torch.full_like(charge_left, rules.charge_steps), charge_left)
    left = torch.where(charging, left - 1, left)
    return dict(
        hold=dock | busy, end_dock=end_dock, charging=charging, free_step=charging | end_dock,
        charge_left=left, charges=charges + start.long(),
    )


def charge_energy(energy: torch.Tensor, budget: torch.Tensor, charging: torch.Tensor,
                  charge_left: torch.Tensor, charge_steps: int) -> torch.Tensor:
    """Battery after a charging step: ``+ budget / charge_steps``, full when the charge ends.

    Args:
        energy: float ``[B]``, energy before the step.
        budget: float ``[B]``, the battery's capacity.
        charging: bool ``[B]``, robots charging this step.
        charge_left: long ``[B]``, charging steps left *after* this one (0 = the charge ends now).
        charge_steps: steps a full charge lasts.
    """
    refilled = torch.minimum(energy + budget / charge_steps, budget)
    refilled = torch.where(charge_left <= 0, budget, refilled)
    return torch.where(charging, refilled, energy)


def mission_end(
    covered: torch.Tensor,
    at_base: torch.Tensor,
    empty: torch.Tensor,
    end_dock: torch.Tensor,
    charges: torch.Tensor,
    charge_left: torch.Tensor,
    rules: MissionRules,
    max_charges: "torch.Tensor | None" = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(terminated, success, stranded)``, bool ``[B]`` each, after the step.

    Args:
        covered: every coverable cell visited.
        at_base: robot at its base.
        empty: battery at 0.
        end_dock: a dock that ends the episode (:func:`dock_phase`).
        charges: charges started so far.
        charge_left: charging steps left (a charging robot is never out of energy for good).
        rules: the mission options.
        max_charges: as in :func:`dock_phase` (a robot with limit 0 ends exactly as with
            ``return_to_base``: an empty battery ends its episode, at the base or not).
    """
    home_needed = rules.return_to_base or rules.recharge > 0
    success = covered & (at_base if home_needed else torch.ones_like(covered))
    stranded = empty & ~at_base if home_needed else torch.zeros_like(covered)
    if rules.recharge > 0:
        out_of_charges = charges >= (rules.recharge if max_charges is None else max_charges)
        dead = stranded | (empty & at_base & out_of_charges & (charge_left <= 0))
    else:
        dead = empty
    terminated = success | dead | end_dock
    return terminated, success, stranded


def mission_max_steps(max_steps: torch.Tensor, rules: MissionRules,
                      max_charges: "torch.Tensor | None" = None) -> torch.Tensor:
    """Truncation horizon with recharging: the plain horizon per battery, plus the charging steps
    (per robot with ``max_charges``, as in :func:`dock_phase`)."""
    if rules.recharge <= 0:
        return max_steps
    n = rules.recharge if max_charges is None else max_charges
    return max_steps * (n + 1) + n * rules.charge_steps


def draw_charge_limits(rules: MissionRules, n: int, rng, device) -> torch.Tensor:
    """Long ``[n]``: the charge limits of ``n`` new episodes. ``rules.recharge`` for each when
    ``rules.recharge_fraction`` is 1 (no draw: the seeded runs of a recharge env are unchanged);
    otherwise each episode recharges with probability ``recharge_fraction`` (one uniform draw per
    episode from the numpy generator ``rng``, the env's seeded one, after the budget factors) and
    runs ``return_to_base`` (limit 0) otherwise."""
    full = torch.full((n,), int(rules.recharge), dtype=torch.long, device=device)
    if rules.recharge <= 0 or rules.recharge_fraction >= 1.0:
        return full
    pick = torch.as_tensor(rng.random(n) < rules.recharge_fraction, device=device)
    return torch.where(pick, full, torch.zeros_like(full))


def home_deficit(energy: torch.Tensor, home_distance: torch.Tensor) -> torch.Tensor:
    """Float ``[B]``: ``max(0, d + HOME_MARGIN - E)``, the energy missing for the walk home with its
    margin (0 with no known path home, ``d < 0``): the potential of ``reward.home_shaping``."""
    d = home_distance.float()
    return torch.where(d < 0, 0.0, (d + HOME_MARGIN - energy).clamp(min=0))


def draw_budget_factors(factor, n: int, rng, device) -> "float | torch.Tensor":
    """The budget factors of ``n`` new episodes: ``factor`` itself when it is a number; for a
    ``(lo, hi)`` pair, ``n`` draws uniform in ``[lo, hi]`` from the numpy generator ``rng`` (the
    env's seeded one, after the bases), float32 on ``device``."""
    if not isinstance(factor, tuple):
        return factor
    lo, hi = factor
    return torch.as_tensor(rng.uniform(lo, hi, n), dtype=torch.float32, device=device)


def coverage_per_charge(coverage: float, charges: float) -> float:
    """Coverage per battery used: ``coverage / (charges + 1)`` (the first battery counts)."""
    return coverage / (charges + 1.0)


# ----------------------------------------------------------------------------------------------
# The known path home
# ----------------------------------------------------------------------------------------------


def _neighbours(cells: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """4-neighbours (up, down, left, right) ``[k, 4]`` of flat cells of an ``[n, H, W]`` grid, and
    which of them lie on the same map (flat index = ``(b * H + r) * W + c``)."""
    r, c = (cells // width) % height, cells % width
    nb = torch.stack([cells - width, cells + width, cells - 1, cells + 1], -1)
    valid = torch.stack([r > 0, r < height - 1, c > 0, c < width - 1], -1)
    return nb, valid


def relax_home_distance(dist: torch.Tensor, free: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """Update a distance field after the cells ``seeds`` became known free (a local wavefront).

    Each seed first takes ``1 + min`` of its neighbours' distances; then every cell whose distance
    dropped offers ``its distance + 1`` to its known-free neighbours, and those that improve form
    the next wavefront, until none improves. The work is proportional to the cells whose distance
    changes (usually the seed alone), never to the map size: that is what makes the field cheap
    to keep up to date every step. Distances only decrease here, so a known-free cell that became
    an obstacle needs a field from scratch (:func:`home_distance_field`).

    Args:
        dist: long ``[n, H, W]``: exact distances over the known-free cells before ``seeds``
            (:data:`NO_PATH` where no known path leads home).
        free: bool ``[n, H, W]``: the known-free cells, ``seeds`` included.
        seeds: long ``[k]``: distinct flat indices ``(b * H + r) * W + c`` of the new free cells.

    Returns:
        The updated field (a new tensor).
    """
    n, height, width = dist.shape
    d = dist.reshape(-1).clone()
    f = free.reshape(-1)
    last = d.numel() - 1
    if seeds.numel():
        nb, valid = _neighbours(seeds, height, width)
        pulled = torch.where(valid, d[nb.clamp(0, last)], NO_PATH).amin(-1) + 1
        d[seeds] = torch.minimum(d[seeds], pulled).clamp(max=NO_PATH)
        front = seeds[d[seeds] < NO_PATH]
    else:
        front = seeds
    while front.numel():
        nb, valid = _neighbours(front, height, width)
        nb = nb.clamp(0, last)
        offer = (d[front] + 1)[:, None].expand_as(nb)
        better = valid & f[nb] & (offer < d[nb])
        cells, vals = nb[better], offer[better]
        if not cells.numel():
            break
        d.scatter_reduce_(0, cells, vals, reduce="amin")
        front = torch.unique(cells)
    return d.view(n, height, width)


def home_distance_field(free: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """Distances to the base over known-free cells, from scratch (long ``[n, H, W]``): the same
    wavefront as :func:`relax_home_distance`, grown from the bases (a breadth-first search).

    Args:
        free: bool ``[n, H, W]``, cells known to be free.
        base: long ``[n, 2]``, base cells (known free: the robot starts there).
    """
    n, height, width = free.shape
    dist = torch.full(free.shape, NO_PATH, dtype=torch.long, device=free.device)
    ar = torch.arange(n, device=free.device)
    free = free.clone()
    free[ar, base[:, 0], base[:, 1]] = True
    dist[ar, base[:, 0], base[:, 1]] = 0
    seeds = (ar * height + base[:, 0]) * width + base[:, 1]
    return relax_home_distance(dist, free, seeds)


def update_home_distance(
    dist: torch.Tensor, free_before: torch.Tensor, free_now: torch.Tensor, base: torch.Tensor
) -> torch.Tensor:
    """The distance field after the known-free set went from ``free_before`` to ``free_now``.

    Robots that only gained free cells are updated by the local wavefront from those cells
    (cheap); robots that lost one (a dynamic obstacle seen on a cell once known free) are
    recomputed from scratch; the others keep their field.

    Args:
        dist: long ``[B, H, W]``, the current field.
        free_before: bool ``[B, H, W]``, known-free cells when ``dist`` was computed.
        free_now: bool ``[B, H, W]``, known-free cells now.
        base: long ``[B, 2]``, base cells.
    """
    lost_cells = free_before & ~free_now
    lost = lost_cells.flatten(1).any(1)
    gained = free_now & ~free_before & ~lost[:, None, None]
    seeds = gained.reshape(-1).nonzero().reshape(-1)
    if seeds.numel():
        dist = relax_home_distance(dist, free_now, seeds)
    if bool(lost.any()):
        dist = dist.clone()
        lo = lost.nonzero().reshape(-1)
        dist[lo] = home_distance_field(free_now[lo], base[lo])
    return dist


def distance_at(dist: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Long ``[B]``: the field at each robot's cell, ``-1`` where no known path leads home."""
    ar = torch.arange(dist.shape[0], device=dist.device)
    d = dist[ar, pos[:, 0], pos[:, 1]]
    return torch.where(d >= NO_PATH, torch.full_like(d, -1), d)


class HomeDistance:
    """The known path home of every robot of a :class:`permqn.world.core.World`, as a view.

    Holds the distance field ``dist`` (long ``[B, H, W]``, :data:`NO_PATH` where no known path leads
    home) over the cells each robot knows to be free. :meth:`reset` computes it from scratch for new
    episodes (after the world sensed from the bases); :meth:`update` keeps it exact after a step
    from the step's :class:`permqn.world.core.Events`: the touched cells that became known free
    seed the local wavefront (:func:`relax_home_distance`), and a robot that lost a known-free cell
    (a dynamic obstacle sensed there: only with dynamic obstacles) is recomputed from scratch.
    """

    def __init__(self, world):
        self.world = world
        self.dist = torch.full((world.B, world.H, world.W), NO_PATH, dtype=torch.long, device=world.device)

    def reset(self, idx: torch.Tensor) -> None:
        w = self.world
        self.dist[idx] = home_distance_field(w.known[idx] == FREE, w.base[idx])

    def update(self, events) -> None:
        w = self.world
        flat = events.touched + w.cell_offset[:, None]
        now = w.known.view(-1)[flat] == FREE  # visited cells keep the FREE code in ``known``
        before = (events.touched_old == FREE) | (events.touched_old == VISITED)
        first = events.touched_first
        lost = (before & ~now & first).any(1) if w.n_dynamic else None
        gained = now & ~before & first
        if lost is not None:
            gained &= ~lost[:, None]
        seeds = flat[gained]
        if seeds.numel():
            self.dist = relax_home_distance(self.dist, w.known == FREE, seeds)
        if lost is not None and bool(lost.any()):
            lo = lost.nonzero().reshape(-1)
            self.dist[lo] = home_distance_field(w.known[lo] == FREE, w.base[lo])

    def distance(self) -> torch.Tensor:
        """Long ``[B]``: the length of each robot's shortest known path home, ``-1`` for none."""
        return distance_at(self.dist, self.world.pos)

    def fraction(self) -> torch.Tensor:
        """Float ``[B]`` in ``[0, 1]``: the path home as a fraction of the battery's capacity (1 when
        no known path leads home): the ``home_distance`` observation channel."""
        d = self.distance().float()
        return torch.where(d < 0, 1.0, d / self.world.budget).clamp(0, 1)

    def moves(self) -> torch.Tensor:
        """Bool ``[B, 4]`` in action order: the moves that start a shortest known path home (the
        neighbours one closer to the base; none at the base or with no known path): the
        ``home_guide`` channel."""
        w = self.world
        d = self.distance()
        from permqn.world.cells import neighbours

        nr, nc, inside = neighbours(w.pos, w.H, w.W)
        nd = self.dist[w.batch_index[:, None], nr, nc]
        return inside & (d[:, None] > 0) & (nd == (d - 1)[:, None])

    def spare(self, scale: float = HOME_SPARE_SCALE) -> torch.Tensor:
        """Float ``[B]`` in ``[0, 1]``: ``(E - d - HOME_MARGIN) / scale`` clipped (1 with no known path
        home): the ``home_spare`` plane; 0 means "go home now" to keep the margin."""
        d = self.distance().float()
        spare = (self.world.energy - d - HOME_MARGIN) / scale
        return torch.where(d < 0, 1.0, spare).clamp(0, 1)


class HomePlanes:
    """The mission planes of the observation, a view on a :class:`HomeDistance` (ours, docs/missions.md).

    ``home_guide`` (255 at the crop's 4-neighbours of the robot that start a shortest known path
    home), ``home_spare`` (a constant plane: :meth:`HomeDistance.spare` at ``spare_steps``) and, with
    ``closer``, ``home_closer`` (constant: 255 when the last move brought the robot one step closer
    to the base along its known path, a one-step memory of having turned home). The env calls
    :meth:`before_step` and :meth:`after_step` around each world step and :meth:`reset` for new
    episodes; :meth:`planes` renders them.

    Args:
        home: the known path home of every robot.
        crop: the observation's crop side ``L`` (odd).
        spare_steps: steps of spare energy that fill ``home_spare``.
        closer: add the ``home_closer`` plane.
    """

    def __init__(self, home: HomeDistance, crop: int, spare_steps: float = HOME_SPARE_SCALE, closer: bool = False):
        from permqn.world.observation import crop_neighbour_pixels

        if not spare_steps > 0:
            raise ValueError(f"home_spare_steps must be > 0, got {spare_steps}")
        self.home, self.crop = home, int(crop)
        self.spare_steps, self.closer = float(spare_steps), bool(closer)
        self.names = ["home_guide", "home_spare"] + (["home_closer"] if self.closer else [])
        dev = home.world.device
        self._px = torch.tensor(crop_neighbour_pixels(self.crop), device=dev)  # home_guide's pixels
        self._closer = torch.zeros(home.world.B, dtype=torch.bool, device=dev)
        self._d_prev: Optional[torch.Tensor] = None

    def reset(self, idx: torch.Tensor) -> None:
        self._closer[idx] = False

    def before_step(self) -> None:
        if self.closer:
            self._d_prev = self.home.distance()

    def after_step(self) -> None:
        """After the world step and :meth:`HomeDistance.update`."""
        if self.closer:
            d, prev = self.home.distance(), self._d_prev
            self._closer = (prev > 0) & (d >= 0) & (d == prev - 1)

    def planes(self) -> torch.Tensor:
        """uint8 ``[B, len(names), L, L]``."""
        B, L = self.home.world.B, self.crop
        planes = torch.zeros(B, len(self.names), L * L, dtype=torch.uint8, device=self._px.device)
        planes[:, 0, self._px] = self.home.moves().to(torch.uint8) * 255
        planes[:, 1] = (self.home.spare(self.spare_steps) * 255).round().to(torch.uint8)[:, None]
        if self.closer:
            planes[:, 2] = self._closer.to(torch.uint8)[:, None] * 255
        return planes.view(B, len(self.names), L, L)
