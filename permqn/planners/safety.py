"""The safe-return shield: a torchrl module that keeps any policy from being stranded.

:class:`SafeReturn` wraps any policy (a classical baseline, a learned agent's greedy actor, a
random one) that writes ``"action"``. Every step it lets the wrapped action through while the
remaining energy still covers the robot's shortest *known* path home plus a margin after that
action (:func:`must_return`); once it does not, it takes over: it walks the known path home and,
with the env's dock action, docks there (which ends a ``return_to_base`` episode, or charges with
``recharge``; after a charge the wrapped policy resumes). Without the dock action it stays at the
base by bumping a known obstacle or the map edge (the pre-mission behaviour).

Why it never strands a robot (unit action costs, static map): the wrapped action is allowed only
while ``E >= d + 2 + margin``; that action costs at most 1 and moves the robot at most one cell,
so afterwards ``E' >= d' + 1 + margin`` and the walk home (``d'`` steps of cost 1) ends with at
least ``1 + margin`` units left. With terrain costs or dynamic obstacles (which can block the
path and make it longer) this is a heuristic: raise ``margin``.

It reads what the robot knows: ``"known_map"`` (to plan the walk home), ``"position"``,
``"base"``, ``"energy"``, ``"battery"``, ``"step_count"``, and, when the env provides them,
``"home_distance"`` (the env's incremental distance field, :mod:`permqn.world.missions`: no search at
all to decide) and ``"charging"``. It writes ``"shield"`` (bool, batch shape: the shield chose this
step's action), which :func:`permqn.evaluation.episodes.run_episodes` counts (``shielded``,
``shield_steps``).
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.planners.classical import (
    KNOWN_FREE,
    batch_view,
    Plan,
    write_action,
    shortest_path,
    stay_action,
    step_action,
)
from permqn.world.missions import DOCK


def must_return(energy: torch.Tensor, home_distance: torch.Tensor, margin: float) -> torch.Tensor:
    """Whether the robot must head home now: ``E < d + 2 + margin`` (bool, same shape).

    ``d`` is the length of the shortest known path home; one more action of the wrapped policy
    (cost 1, at most one cell further) must leave ``E - 1 >= (d + 1) + margin``. A robot with no
    known path home (``d < 0``, only with dynamic obstacles) is left to its policy: there is
    nothing the rule could do.

    Args:
        energy: remaining energy units.
        home_distance: shortest known path home, ``-1`` for none.
        margin: spare energy units kept beyond the path home.
    """
    return (home_distance >= 0) & (energy < home_distance + 2 + margin)


def next_cell_home(plan, codes: bytes, height: int, width: int, cell: int, home: int) -> Optional[int]:
    """The next cell of the walk home from ``cell`` over known free cells: the cached ``plan``'s while
    it is a plan home that still holds, else a new shortest path (then cached); ``None`` when no
    known way home exists."""
    nxt = plan.next_cell(codes, width, cell, home) if plan.home else None
    if nxt is None:
        path = shortest_path(codes, height, width, cell, KNOWN_FREE, goal=home)
        if not path:
            return None
        plan.set(path, home=True)
        nxt = path[0]
    return nxt


class SafeReturn(TensorDictModuleBase):
    """Wrap any policy with the safe-return rule (see the module docstring).

    Args:
        policy: any policy ``td -> td`` writing ``"action"``.
        env: the env it acts in: its ``dock`` attribute says whether the dock action exists.
        margin: spare energy units kept beyond the path home (default 2: ours).
        dock: override the dock detection (``None`` = ``env.dock``, False without an env).
    """

    def __init__(self, policy: Any, env: Any = None, margin: float = 2.0, dock: Optional[bool] = None):
        super().__init__()
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.policy = policy
        self.margin = float(margin)
        self.dock = bool(getattr(env, "dock", False)) if dock is None else bool(dock)
        self.in_keys = ["known_map", "position", "base", "energy", "step_count"]
        self.out_keys = ["action", "shield"]
        self._bound: list[Optional[float]] = []  # upper bound on d without the env's field (None = search)
        self._active: list[bool] = []
        self._plans: list[Plan] = []
        #: per robot, this episode: times the shield took over, and steps it chose the action
        self.takeovers: list[int] = []
        self.steps: list[int] = []

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.policy(td)
        known, pos, base, new = batch_view(td)
        n, height, width = known.shape
        energy = td.get("energy").reshape(-1)
        keys = td.keys()
        d_env = td.get("home_distance").reshape(-1) if "home_distance" in keys else None
        trigger = must_return(energy, d_env, self.margin).tolist() if d_env is not None else None
        charging = td.get("charging").reshape(-1).tolist() if "charging" in keys else [0] * n
        full = (td.get("battery").reshape(-1) >= 1.0).tolist() if "battery" in keys else [False] * n
        energy = energy.tolist()
        while len(self._plans) < n:
            self._bound.append(None)
            self._active.append(False)
            self._plans.append(Plan())
            self.takeovers.append(0)
            self.steps.append(0)
        actions = td.get("action").reshape(-1).tolist()
        shield = [False] * n
        for b in range(n):
            if new[b]:
                self._bound[b], self._active[b] = None, False
                self._plans[b].clear()
                self.takeovers[b] = self.steps[b] = 0
            if charging[b] > 0:  # the env ignores actions while charging
                continue
            codes = known[b].tobytes()
            cell = pos[b][0] * width + pos[b][1]
            home = base[b][0] * width + base[b][1]
            if self._active[b] and cell == home and full[b]:  # charged: the wrapped policy resumes
                self._active[b] = False
                self._bound[b] = None
            if not self._active[b]:
                unsafe = trigger[b] if trigger is not None else not self._safe(b, codes, height, width, cell, home, energy[b])
                if unsafe:
                    self._active[b] = True
                    self.takeovers[b] += 1
            if self._active[b]:
                actions[b] = self._go_home(b, codes, height, width, cell, home)
                shield[b] = True
                self.steps[b] += 1
        write_action(td, actions)
        td.set("shield", torch.tensor(shield, dtype=torch.bool, device=td.get("position").device).reshape(td.batch_size))
        return td

    def forget(self, rows, plans: bool = False) -> None:
        """Drop the distance bound carried for ``rows`` (flat batch indices; with ``plans`` their
        cached walk home too): their next step searches again. For a map that changed by more
        than the robot's own move (a team mate that stopped for good in the way home), or a robot
        moved off its walk home by its caller."""
        for b in rows:
            if b < len(self._bound):
                self._bound[b] = None
                if plans:
                    self._plans[b].clear()

    def _safe(self, b, codes, height, width, cell, home, energy) -> bool:
        """The rule without the env's distance field: a search, and a bound carried between them.

        ``d`` changes by at most one per step, so after an exact search the rule carries the
        bound ``d + steps since`` and searches again only when the bound comes within reach of
        the threshold.
        """
        need = lambda d: d + 2 + self.margin  # noqa: E731
        bound = self._bound[b]
        if bound is None or energy < need(bound):
            path = shortest_path(codes, height, width, cell, KNOWN_FREE, goal=home)
            if path is None:  # no known way home (dynamic obstacles): nothing to protect
                self._bound[b] = None
                return True
            bound = len(path)
            if energy < need(bound):
                return False
        self._bound[b] = bound + 1  # the coming action moves the robot at most one cell
        return True

    def _go_home(self, b, codes, height, width, cell, home) -> int:
        if cell == home:
            return DOCK if self.dock else stay_action(codes, height, width, cell)
        plan = self._plans[b]
        plan.home = True
        nxt = next_cell_home(plan, codes, height, width, cell, home)
        return stay_action(codes, height, width, cell) if nxt is None else step_action(cell, nxt, width)
