"""Team baselines (docs/teams.md#baselines): K frontier robots, uncoordinated or coordinated.

Both are policies over a :class:`permqn.envs.team.TeamEnv` step (built with
``include_known_map=True``): they read ``("agents", "known_map")``, ``"position"``, ``"base"``,
``"out"`` and the team's ``"team_step_count"`` (0 marks a new episode) and write
``("agents", "action")`` (long ``[B, K]``). They read what the robots know, never the true map.

* :class:`FrontierTeamPolicy` (``frontier-team``) -- K independent frontier robots: each walks
  the shortest known path to its own nearest cell still to cover (unknown or known free, not
  visited) on its known map (the team's, with full communication), with no coordination.
* :class:`CoordinatedFrontierPolicy` (``coordinated-frontier``) -- coordinated frontier
  exploration after Burgard et al. (2005): frontier cells (cells still to cover that touch a
  known-free cell) start with utility 1; a robot needing a target takes the frontier cell
  maximising ``U - beta * cost`` (cost: its known-path length, from the layers of a breadth-first
  search, :func:`permqn.world.search.breadth_first_layers`, stopped once ``1 - beta * depth`` cannot
  beat the best so far), after the utility around every other robot's target ``t`` was reduced
  (:func:`utility`: ``U <- U * (1 - P(|c - t|))``, ``P`` falling linearly from 1 at the target to
  0 at ``radius``, :func:`visit_probability`). At the start of an
  episode the robots choose in index order, each after the targets of those before; later a robot
  chooses again, against the others' current targets, when its target got covered, turned out to
  be an obstacle, or was reached (a simplification of re-running the whole assignment: ours).

Shared by both (ours): paths run over cells not known to be obstacles (unknown cells included);
the other robots' current cells count as obstacles for the path, and when only a robot stands
in the way the robot steps along the path ignoring robots (a blocked move, i.e. it waits). A robot
that has not moved for :attr:`TeamPlanner.STUCK_STEPS` steps takes a random free neighbour
(a seeded generator) to break a standoff in a corridor. With nothing left to cover a robot walks
home over known-free cells and stays (a bump into a known obstacle or the edge). Paths are the
project's breadth-first search, :func:`permqn.world.search.shortest_path`, cached per robot
(:class:`permqn.planners.classical.Plan`) and replanned when they no longer hold.
:class:`TeamSafeReturn` puts each robot under the safe-return shield
(:class:`permqn.planners.safety.SafeReturn`).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.names import TEAM_PLANNERS
from permqn.planners.classical import KNOWN_FREE, NOT_OBSTACLE, OPEN, Plan, neighbour, stay_action, step_action
from permqn.planners.safety import SafeReturn, next_cell_home
from permqn.world.cells import FREE, NEIGHBOUR_OFFSETS, OBSTACLE, UNKNOWN, VISITED
from permqn.world.search import breadth_first_layers, shortest_path

__all__ = ["TEAM_POLICIES", "CoordinatedFrontierPolicy", "FrontierTeamPolicy", "TeamPlanner", "TeamSafeReturn",
           "is_frontier", "make_team_policy", "reduce_utility", "utility", "visit_probability"]

#: The team policies by name (eval.py ``--policy``).
TEAM_POLICIES = TEAM_PLANNERS

#: Default ``beta`` (utility given up per cell of path) and ``radius`` (cells) of the coordinated
#: frontier (ours: the best of a small sweep, beta in {0.005, 0.02, 0.1, 0.5} x radius in {4, 8, 16},
#: on generated maps, not the shipped ones: docs/teams.md#baselines). A target 10 cells further
#: is worth it when it is free of the others' targets.
BETA = 0.1
RADIUS = 16.0


def visit_probability(d: float, radius: float) -> float:
    """``P(d) = max(0, 1 - d / radius)``: how likely a cell at distance ``d`` (cells, Euclidean)
    from another robot's target gets covered by that robot (1 at the target, 0 from ``radius``)."""
    return max(0.0, 1.0 - float(d) / float(radius))


def reduce_utility(u: float, cell: tuple[int, int], target: tuple[int, int], radius: float) -> float:
    """Burgard's reduction of a frontier cell's utility ``u`` around an assigned ``target``:
    ``u * (1 - P(|cell - target|))`` (Euclidean distance in cells)."""
    return u * (1.0 - visit_probability(math.hypot(cell[0] - target[0], cell[1] - target[1]), radius))


def utility(cell: tuple[int, int], targets: list[tuple[int, int]], radius: float) -> float:
    """A frontier cell's utility given the other robots' targets: 1 reduced by each in turn."""
    u = 1.0
    for t in targets:
        u = reduce_utility(u, cell, t, radius)
    return u


#: Codes a frontier cell touches (known free, visited or not).
_SEEN = tuple(code in (FREE, VISITED) for code in range(4))


def is_frontier(codes: bytes, height: int, width: int, cell: int) -> bool:
    """A cell still to cover (unknown or free, not visited) with a known-free 4-neighbour."""
    if not OPEN[codes[cell]]:
        return False
    for a in range(4):
        nb = neighbour(cell, a, height, width)
        if nb is not None and _SEEN[codes[nb]]:
            return True
    return False


class TeamPlanner(TensorDictModuleBase):
    """The machinery of the team baselines: per-robot targets and plans, robots as obstacles,
    standoffs, going home. A subclass gives :meth:`plan`."""

    #: Steps without a move after which a robot takes a random free neighbour (ours).
    STUCK_STEPS = 3
    #: The planners never read the ``observation`` (the team evaluation then skips rendering it).
    reads_observation = False

    def __init__(self, env: Any = None, seed: int = 0):
        super().__init__()
        self.in_keys = [("agents", "known_map"), ("agents", "position"), ("agents", "base"), ("agents", "out"),
                        "team_step_count"]
        self.out_keys = [("agents", "action")]
        self.rng = np.random.default_rng(seed)
        self._state: dict[int, dict] = {}

    def _team_state(self, b: int, K: int, new: bool) -> dict:
        if new or b not in self._state:
            self._state[b] = dict(plans=[Plan() for _ in range(K)], targets=[None] * K, last=[None] * K,
                                  still=[0] * K, home=[False] * K)
        return self._state[b]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        a = td.get("agents")
        if "known_map" not in a.keys():
            raise KeyError("team planners read ('agents', 'known_map'): build the TeamEnv with include_known_map=True")
        known = a.get("known_map").to("cpu", torch.int8).numpy()
        B, K, H, W = known.shape
        pos = a.get("position").cpu().tolist()
        base = a.get("base").cpu().tolist()
        out = a.get("out").reshape(B, K).cpu().tolist()
        new = (td.get("team_step_count").reshape(B) == 0).tolist()
        shared = bool(K == 1 or (known == known[:, :1]).all())
        actions = []
        for b in range(B):
            st = self._team_state(b, K, new[b])
            cells = [p[0] * W + p[1] for p in pos[b]]
            row = []
            team_codes = None
            for k in range(K):
                if out[b][k]:
                    row.append(0)
                    continue
                if team_codes is None or not shared:
                    team_codes = known[b, k].tobytes()
                    marked = bytearray(team_codes)
                    for c in cells:
                        marked[c] = OBSTACLE
                    blocked = bytes(marked)
                row.append(self._act(st, b, k, known[b, k], team_codes, blocked, H, W, cells,
                                     base[b][k][0] * W + base[b][k][1]))
            actions.append(row)
        td.set(("agents", "action"), torch.tensor(actions, dtype=torch.long, device=a.get("position").device))
        return td

    def _act(self, st, b, k, known, codes, blocked, H, W, cells, home) -> int:
        cell = cells[k]
        st["still"][k] = st["still"][k] + 1 if st["last"][k] == cell else 0
        st["last"][k] = cell
        if st["still"][k] >= self.STUCK_STEPS:  # a standoff: a random free neighbour
            free = [a for a in range(4) if (nb := neighbour(cell, a, H, W)) is not None and NOT_OBSTACLE[blocked[nb]]]
            if free:
                st["still"][k] = 0
                st["plans"][k].clear()
                return int(free[int(self.rng.integers(len(free)))])
        nxt = self.plan(st, b, k, known, codes, blocked, H, W, cell)
        if nxt is None:  # nothing reachable to cover: home, and stay
            plan = st["plans"][k]
            if cell == home:
                plan.clear()
                return stay_action(codes, H, W, cell)
            nxt = next_cell_home(plan, codes, H, W, cell, home)
            if nxt is None:
                return stay_action(codes, H, W, cell)
        return step_action(cell, nxt, W)

    def plan(self, st, b, k, known, codes, blocked, H, W, cell) -> Optional[int]:
        """The next cell of robot ``k`` towards what it covers, or ``None`` (nothing reachable)."""
        raise NotImplementedError

    @staticmethod
    def path_step(plan: Plan, codes: bytes, blocked: bytes, H: int, W: int, cell: int, goal: Optional[int]):
        """Follow or (re)plan a path to the nearest cell to cover (``goal=None``) or to ``goal``:
        around the other robots when possible, else through them (waiting). ``None``: no path."""
        nxt = plan.next_cell(blocked, W, cell, goal) if not plan.home else None
        if nxt is not None and (goal is None or plan.cells[0] == goal):
            return nxt
        for grid in (blocked, codes):
            if goal is None:
                path = shortest_path(grid, H, W, cell, NOT_OBSTACLE, target=OPEN)
            else:
                path = shortest_path(grid, H, W, cell, NOT_OBSTACLE, goal=goal)
            if path:
                plan.set(path, home=False)
                return path[0]
        plan.clear()
        return None


class FrontierTeamPolicy(TeamPlanner):
    """K independent nearest-frontier robots (no coordination; see the module docstring)."""

    def plan(self, st, b, k, known, codes, blocked, H, W, cell) -> Optional[int]:
        return self.path_step(st["plans"][k], codes, blocked, H, W, cell, None)


class CoordinatedFrontierPolicy(TeamPlanner):
    """Coordinated frontier exploration after Burgard et al. (2005) (see the module docstring).

    Args:
        env: the TeamEnv (unused beyond the interface).
        beta: utility given up per cell of path (the cost weight).
        radius: cells around another robot's target where the utility is reduced.
        seed: seed of the standoff moves.
    """

    def __init__(self, env: Any = None, beta: float = BETA, radius: float = RADIUS, seed: int = 0):
        super().__init__(env, seed)
        if not beta >= 0 or not radius > 0:
            raise ValueError(f"beta must be >= 0 and radius > 0, got {beta}, {radius}")
        self.beta, self.radius = float(beta), float(radius)

    def plan(self, st, b, k, known, codes, blocked, H, W, cell) -> Optional[int]:
        targets = st["targets"]
        t = targets[k]
        if t is None or t == cell or not OPEN[codes[t]]:
            # at an episode's start every robot chooses in index order: robot k after robots < k
            targets[k] = t = self.choose(codes, cell, [x for j, x in enumerate(targets) if j != k and x is not None],
                                         H, W)
            st["plans"][k].clear()
        if t is None:
            return None
        nxt = self.path_step(st["plans"][k], codes, blocked, H, W, cell, t)
        if nxt is None:  # the target cannot be reached (walled in): choose again next step
            targets[k] = None
            return self.path_step(st["plans"][k], codes, blocked, H, W, cell, None)
        return nxt

    def choose(self, codes: bytes, cell: int, others: list[int], H: int, W: int) -> Optional[int]:
        """The frontier cell maximising ``U - beta * cost`` for a robot at ``cell``, given the
        others' targets (flat cells), the first met on a tie; ``None`` when none is reachable."""
        targets = [divmod(t, W) for t in others]
        best, best_score = None, -math.inf
        for depth, layer in enumerate(breadth_first_layers(codes, H, W, cell, NOT_OBSTACLE), 1):
            if 1.0 - self.beta * depth <= best_score:  # no farther cell can do better (U <= 1)
                break
            for c in layer:
                if is_frontier(codes, H, W, c):
                    score = utility(divmod(c, W), targets, self.radius) - self.beta * depth
                    if score > best_score:
                        best, best_score = c, score
        return best


class TeamSafeReturn(TensorDictModuleBase):
    """Each robot of a team policy under the safe-return shield (:class:`permqn.planners.safety.SafeReturn`).

    The team policy acts first; the shield then sees every robot as a row of a flat batch
    (``B * K``) and takes over the robots whose energy only just covers their known path home.
    It writes ``("agents", "shield")``.

    Mates can stand in the way home for good: a mate out (docked for good, or stranded) never
    moves again, and a mate the shield has brought home stays on its base. So each robot plans
    home over its known map with its mates' bases and the out mates' cells as obstacles (the
    distance it keeps is then one no mate can lengthen; live mates on the way cost blocked moves,
    which ``margin`` pays). When a mate goes out the team's robots search their way home again. A
    robot at home that must stay without a dock action bumps into the edge, a known obstacle, or a
    mate that cannot leave before it moves (out, later in the step order, or staying too), rather
    than stepping out into the depot. Two shielded robots whose walks home swap cells (a
    standoff in a corridor: both moves blocked, every step) are untangled. A base whose every way
    in crosses another base is not protected (no path home is known then).
    """

    def __init__(self, policy: Any, env: Any = None, margin: float = 2.0):
        super().__init__()
        self.policy = policy
        self.shield = SafeReturn(lambda td: td, env, margin=margin)
        self._gone = torch.zeros(0, 0, dtype=torch.bool)
        self.in_keys = list(policy.in_keys) + [("agents", "energy")]
        self.reads_observation = getattr(policy, "reads_observation", True)
        self.out_keys = [("agents", "action"), ("agents", "shield")]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.policy(td)
        a = td.get("agents")
        B, K = a.batch_size
        keys = ["known_map", "position", "base", "energy", "battery", "charging", "action"]
        flat = TensorDict({key: a.get(key).reshape(B * K, *a.get(key).shape[2:]) for key in keys if key in a.keys()},
                          batch_size=[B * K])
        flat["step_count"] = a.get("step_count").reshape(B * K, 1)
        gone = a.get("out").reshape(B, K)
        pos, base = a.get("position"), a.get("base")
        if K > 1:
            known = flat["known_map"].reshape(B, K, *flat["known_map"].shape[1:]).clone()
            H, W = known.shape[-2:]
            ks, bs = torch.arange(K, device=known.device), torch.arange(B, device=known.device)[:, None]
            for j in range(K):  # mate j's base, in every other robot's map
                others = ks[ks != j][None, :]
                known[bs, others, base[:, j, 0][:, None], base[:, j, 1][:, None]] = OBSTACLE
            if bool(gone.any()):
                b, k = gone.nonzero(as_tuple=True)
                known[b, :, pos[b, k, 0], pos[b, k, 1]] = OBSTACLE
                new_out = gone & ~self._gone if self._gone.shape == gone.shape else gone
                teams = new_out.any(1).nonzero().reshape(-1).tolist()
                self.shield.forget([t * K + j for t in teams for j in range(K)])
            flat["known_map"] = known.reshape(B * K, H, W)
        self._gone = gone.clone()
        flat = self.shield(flat)
        if K > 1:
            self._untangle(flat, a, B, K)
            self._stay_put(flat, a, B, K)
        out = a.get("out").reshape(B * K)
        td.set(("agents", "action"), flat["action"].reshape(B, K))
        td.set(("agents", "shield"), (flat["shield"] & ~out).reshape(B, K))
        return td

    def _untangle(self, flat: TensorDictBase, a: TensorDictBase, B: int, K: int) -> None:
        """Two shielded robots whose walks home swap their cells would block each other for good
        (a swap is two blocked moves): the later one in the step order walks around the other
        or steps aside (:meth:`_around`), else the earlier one does."""
        act = flat["action"].reshape(B, K)
        sh = flat["shield"].reshape(B, K) & (act < 4) & ~a.get("out").reshape(B, K)
        if int(sh.sum()) < 2:
            return
        pos = a.get("position")
        known = flat["known_map"].reshape(B, K, *flat["known_map"].shape[1:])
        H, W = known.shape[-2:]
        act = act.clone()
        for b in (sh.sum(1) >= 2).nonzero().reshape(-1).tolist():
            cells = {tuple(pos[b, j].tolist()): j for j in range(K)}
            for k in range(K):
                if not bool(sh[b, k]):
                    continue
                r, c = pos[b, k].tolist()
                dr, dc = NEIGHBOUR_OFFSETS[int(act[b, k])]
                j = cells.get((r + dr, c + dc))
                if j is None or j < k or not bool(sh[b, j]):
                    continue
                jr, jc = NEIGHBOUR_OFFSETS[int(act[b, j])]
                if (r + dr + jr, c + dc + jc) != (r, c):
                    continue
                for mover, other in ((j, k), (k, j)):  # the later one walks around, else the earlier
                    move = self._around(known[b, mover], pos[b, mover].tolist(), pos[b, other].tolist(),
                                        a.get("base")[b, mover].tolist(), set(cells) - {tuple(pos[b, mover].tolist())})
                    if move is not None:
                        act[b, mover] = move
                        self.shield.forget([b * K + mover], plans=True)
                        break
        flat["action"] = act.reshape(B * K)

    @staticmethod
    def _around(known: torch.Tensor, cell, blocker, base, mates) -> Optional[int]:
        """A move of a robot on ``cell`` whose way home is blocked by a mate on ``blocker``: the
        first move of a shortest known way home around the mate, else a step aside into a cell
        no robot stands on (known free first, then unknown) to let the mate pass; None if none."""
        H, W = known.shape
        codes = known.to(torch.uint8).clone()
        codes[blocker[0], blocker[1]] = OBSTACLE
        start = cell[0] * W + cell[1]
        path = shortest_path(codes.reshape(-1).tolist(), H, W, start, KNOWN_FREE, goal=base[0] * W + base[1])
        if path:
            return step_action(start, path[0], W)
        for wanted in (FREE, VISITED, UNKNOWN):
            for move, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
                rr, cc = cell[0] + dr, cell[1] + dc
                if 0 <= rr < H and 0 <= cc < W and int(codes[rr, cc]) == wanted and (rr, cc) not in mates:
                    return move
        return None

    def _stay_put(self, flat: TensorDictBase, a: TensorDictBase, B: int, K: int) -> None:
        """Make the stay of shielded robots at home a real one (see the class docstring)."""
        pos, base, gone = a.get("position"), a.get("base"), a.get("out").reshape(B, K)
        act = flat["action"].reshape(B, K)
        parked = flat["shield"].reshape(B, K) & (pos == base).all(-1) & ~gone & (act < 4)
        if not bool(parked.any()):
            return
        known = a.get("known_map")
        H, W = known.shape[-2:]
        act = act.clone()
        for b in parked.any(1).nonzero().reshape(-1).tolist():
            cells = {tuple(pos[b, j].tolist()): j for j in range(K)}
            staying = set()
            for k in range(K):
                if not bool(parked[b, k]):
                    continue
                r, c = pos[b, k].tolist()
                chosen = None
                for move in [int(act[b, k])] + [m for m in range(4) if m != int(act[b, k])]:
                    rr, cc = r + NEIGHBOUR_OFFSETS[move][0], c + NEIGHBOUR_OFFSETS[move][1]
                    if not (0 <= rr < H and 0 <= cc < W) or int(known[b, k, rr, cc]) == OBSTACLE:
                        chosen = move
                        break
                    j = cells.get((rr, cc))
                    if j is not None and j != k and (bool(gone[b, j]) or j > k or j in staying):
                        chosen = move
                        break
                if chosen is not None:
                    act[b, k] = chosen
                    staying.add(k)
        flat["action"] = act.reshape(B * K)


def make_team_policy(name: str, env: Any = None, seed: int = 0, safe_return: bool = False) -> TensorDictModuleBase:
    """A team baseline by name (:data:`TEAM_POLICIES`), optionally under :class:`TeamSafeReturn`."""
    if name == "frontier-team":
        policy = FrontierTeamPolicy(env, seed=seed)
    elif name == "coordinated-frontier":
        policy = CoordinatedFrontierPolicy(env, seed=seed)
    else:
        raise ValueError(f"unknown team policy {name!r}; expected one of {', '.join(TEAM_POLICIES)}")
    return TeamSafeReturn(policy, env) if safe_return else policy
