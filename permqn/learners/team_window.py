"""A learned team explorer: the window scorer per robot, far targets chosen against the team mates,
the team weights fitted by evolution strategies on whole team episodes (docs/teams.md#learned-team).

Why this design. A team's makespan is lost in two places a single robot's policy does not see:
robots that cover the same cells (overlap), and robots that walk to the same far leftover cells
while another region waits (imbalance). Locally, one robot's best move is what the single-robot
window scorer (:mod:`permqn.learners.window`, trained by ES on whole episodes) already knows; what a
team needs on top is *where each robot goes next when its local work is done*, against where its
mates are and are going. So the policy keeps the window scorer for the adjacent cells and replaces
its "first move towards the nearest open cell" by a committed far target chosen as coordinated
frontier exploration does (Burgard et al., 2005), with a small set of team weights
(:data:`PARAM_NAMES`) that ES fits to the mean makespan ratio of whole team episodes on generated
maps (as window-es was fitted to the steps ratio). One set of weights runs any team size K and any
map size: every term is per robot and per mate.

Per robot, every step (all robots decide from the same state; the world then applies the moves in
index order, docs/teams.md#the-rules):

1. **Local**: each adjacent cell still to cover (unknown, or known free and not visited) and not
   occupied by a mate is a candidate, scored by the window scorer (its first block and heading
   weight) minus ``local_weight * sum_mates P(|cell - mate|, local_radius)``; the best is taken
   (ties: action order). ``P(d, r) = max(0, 1 - d / r)``, Euclidean distance in cells.
2. **Far**, when there is no candidate: the robot keeps its far target while it is still to cover
   and not reached; otherwise it takes the cell still to cover that maximises
   ``-beta * depth - target_weight * sum_mates P(|cell - mate's target|, target_radius)
   - mate_weight * sum_mates P(|cell - mate|, mate_radius)
   - [mate_depth < depth] * (nearer_weight + lead_weight * (depth - mate_depth))``
   (``depth``: its breadth-first distance over cells not known to be obstacles, ``mate_depth``
   the same distance from the nearest mate still in; the first met on a tie), and steps along a
   shortest such path, around the mates if it can, else through them (a blocked move: it waits).
   The last term is MinPos's idea (Bautin, Simonin and Charpillet, 2012): leave a cell to a mate
   that is nearer to it by path, so that each robot takes the work no one else is closer to.
3. A robot that has not moved for :data:`STUCK_STEPS` steps takes a free neighbour (a standoff in
   a corridor); with nothing reachable to cover it walks home and stays (a bump into a blocked side).

With ``target_weight = mate_weight = local_weight = nearer_weight = lead_weight = 0`` and a large
``beta`` each robot is the window policy with the nearest open cell as its far target. Nothing of
the true map is read.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.errors import InputError
from permqn.learners import window
from permqn.world import kernels
from permqn.world.cells import FREE, OBSTACLE, VISITED

KIND = "team-window"
#: The team weights, in the order of the parameter vector.
PARAM_NAMES = ("beta", "target_weight", "target_radius", "mate_weight", "mate_radius", "local_weight",
               "local_radius", "crowd_radius", "nearer_weight", "lead_weight")
#: The length of a team checkpoint's weights written before the nearer-mate terms
#: (``nearer_weight``, ``lead_weight``): they read as 0 there (off), so such a model moves as it did.
OLD_PARAMS = 8
#: Where ES starts (ours): the coordinated frontier baseline's beta and radius, the other terms
#: nearly off (ES searches the logarithms of the weights, so a start cannot be exactly 0; a
#: ``crowd_radius`` below 1 never triggers, every robot being at least one cell from its mates).
START_PARAMS = (0.1, 1.0, 16.0, 0.01, 8.0, 0.01, 4.0, 0.5, 0.01, 0.001)
#: Steps without a move after which a robot takes a free neighbour (ours, as the team planners).
STUCK_STEPS = 3
#: Per-robot state the policy keeps between steps: heading, far target (flat cell, -1 none), the
#: last cell, steps without a move, a counter that varies the standoff move, and whether the
#: robot is on its way out of a crowd (step 1 skipped until the target is reached).
STATE_ROWS = 6
#: Units of the team weights (``TeamWindowPolicy(units=...)``, a checkpoint's ``units``): ``cells``
#: (the radii and ``beta`` as they are), or ``share`` (ours): lengths in units of one robot's share
#: of the map, ``L = sqrt(area / K) / SHARE_REF`` cells, where ``area`` is the number of cells of the
#: map's grid not known to be off the map at the episode's start (what every robot knows of the
#: map's extent; never the true map): the radii are multiplied by ``L`` and ``beta`` divided by it,
#: so one set of weights makes the same trade-offs on a 32 x 32 map with 4 robots and on a 256 x 256
#: map with 16 (a depth cost per cell against penalties that fall off over a radius).
UNITS = ("cells", "share")
#: The share side (cells) at which ``share`` units equal cells (ours: one robot's share on the
#: generated training maps, 24-64 cells a side, 2-8 robots).
SHARE_REF = 22.0
#: The weights that are lengths (target_radius, mate_radius, local_radius); ``crowd_radius`` is a
#: switch below 1 and is never scaled.
SCALED_RADII = (2, 4, 6)
#: The weights that are costs per cell (beta, lead_weight): divided by ``L`` in share units.
PER_CELL = (0, 9)


#: The box of the random search that precedes ES (ours): ``(low, high)`` of each team weight,
#: sampled log-uniformly.
PARAM_BOX = ((0.02, 0.5), (0.05, 4.0), (4.0, 48.0), (0.01, 4.0), (2.0, 24.0), (0.01, 300.0), (1.5, 12.0), (0.5, 6.0),
             (0.01, 10.0), (0.001, 0.5))


def sample_params(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` team weight vectors drawn log-uniformly from :data:`PARAM_BOX` (float64 ``[n, 8]``)."""
    lo, hi = np.log(np.array(PARAM_BOX)).T
    return np.exp(rng.uniform(lo, hi, size=(int(n), lo.shape[0])))


def encode(params) -> np.ndarray:
    """The ES coordinates of team weights: their natural logarithms (every weight is > 0 there, and
    a step changes a weight by a factor, whatever its size)."""
    p = check_params(params)
    if not (p > 0).all():
        raise ValueError(f"team weights must be > 0 to be searched in log space, got {p.tolist()}")
    return np.log(p)


def decode(theta) -> np.ndarray:
    """The team weights of ES coordinates (:func:`encode`'s inverse)."""
    return np.exp(np.asarray(theta, dtype=np.float64))


def check_params(params) -> np.ndarray:
    """The team weights as float64 ``[len(PARAM_NAMES)]`` (a ValueError names a wrong length); the
    first :data:`OLD_PARAMS` alone are padded with zeros (the nearer-mate terms off)."""
    p = np.ascontiguousarray(torch.as_tensor(params, dtype=torch.float64).numpy()).reshape(-1)
    if p.shape[0] == OLD_PARAMS:
        p = np.concatenate([p, np.zeros(len(PARAM_NAMES) - OLD_PARAMS)])
    if p.shape[0] != len(PARAM_NAMES):
        raise ValueError(f"team weights must have {len(PARAM_NAMES)} entries ({', '.join(PARAM_NAMES)}; "
                         f"{OLD_PARAMS} in a model written before the last two), got {p.shape[0]}")
    return p


if kernels.numba is not None:
    njit = kernels.njit
    cell_class, score_at = window.cell_class, window.score_at

    @njit()
    def _falloff(dr, dc, radius):
        d = math.sqrt(dr * dr + dc * dc)
        return 1.0 - d / radius if d < radius else 0.0

    @njit()
    def _mates_near(r, c, k, pos, out, radius):
        """``sum_mates P(|(r, c) - mate|, radius)`` over the robots other than ``k`` still in."""
        s = 0.0
        for j in range(pos.shape[0]):
            if j != k and not out[j]:
                s += _falloff(r - pos[j, 0], c - pos[j, 1], radius)
        return s

    @njit()
    def _occupied(r, c, k, pos):
        for j in range(pos.shape[0]):
            if j != k and pos[j, 0] == r and pos[j, 1] == c:
                return True
        return False

    @njit()
    def _to_cover(known, visited, q, W):
        cl = cell_class(known, visited, q // W, q % W, known.shape[0], W)
        return cl == 1 or cl == 3

    @njit()
    def _mates_start(W, k, pos, out, mstamp, mqueue, mdist, sid):
        """Seed the breadth-first search from robot ``k``'s mates still in (:func:`_mates_grow`);
        returns the queue's tail."""
        tail = 0
        for j in range(pos.shape[0]):
            if j != k and not out[j]:
                q = pos[j, 0] * W + pos[j, 1]
                if mstamp[q] != sid:
                    mstamp[q] = sid
                    mdist[q] = 0
                    mqueue[tail] = q
                    tail += 1
        return tail

    @njit()
    def _push_neighbours(known, visited, q, stamp, dist, queue, tail, sid):
        """One breadth-first expansion of cell ``q``: its neighbours not known to be obstacles and
        not yet stamped ``sid`` get ``dist[q] + 1`` and join ``queue`` at ``tail``; returns the
        new tail."""
        H, W = known.shape
        r, c = q // W, q % W
        for a in range(4):
            rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
            if 0 <= rr < H and 0 <= cc < W:
                nb = rr * W + cc
                if stamp[nb] != sid and cell_class(known, visited, rr, cc, H, W) != 0:
                    stamp[nb] = sid
                    dist[nb] = dist[q] + 1
                    queue[tail] = nb
                    tail += 1
        return tail

    @njit()
    def _mates_grow(known, visited, mstamp, mqueue, mdist, sid, head, tail, upto):
        """Grow the mates' search until every cell at most ``upto`` from the nearest mate has its
        distance ``mdist`` (stamped ``sid``; over cells not known to be obstacles); returns the new
        ``(head, tail)``. Grown only as deep as the robot's own search looks, not over the map."""
        while head < tail and mdist[mqueue[head]] < upto:
            tail = _push_neighbours(known, visited, mqueue[head], mstamp, mdist, mqueue, tail, sid)
            head += 1
        return head, tail

    @njit()
    def _choose_target(known, visited, r0, c0, k, pos, out, target, p, stamp, queue, depth, sid, mstamp, mdist,
                       mqueue):
        """The far target of robot ``k`` (flat cell, -1: nothing reachable to cover): step 2."""
        H, W = known.shape
        beta = max(p[0], 1e-3)
        tw, tr = max(p[1], 0.0), max(p[2], 1.0)
        mw, mr = max(p[3], 0.0), max(p[4], 1.0)
        nw, lw = max(p[8], 0.0), max(p[9], 0.0)
        nearer = nw > 0.0 or lw > 0.0
        mhead, mtail = 0, 0
        if nearer:
            mtail = _mates_start(W, k, pos, out, mstamp, mqueue, mdist, sid)
        start = r0 * W + c0
        stamp[start] = sid
        depth[start] = 0
        queue[0] = start
        head, tail = 0, 1
        best, best_s = -1, -1e300
        while head < tail:
            q = queue[head]
            head += 1
            d = depth[q]
            if -beta * d <= best_s:  # the penalties are >= 0: nothing deeper can do better
                break
            r, c = q // W, q % W
            if d > 0 and _to_cover(known, visited, q, W):
                s = -beta * d - mw * _mates_near(r, c, k, pos, out, mr)
                if nearer:  # is a mate nearer? (every cell closer than d to a mate is known then)
                    mhead, mtail = _mates_grow(known, visited, mstamp, mqueue, mdist, sid, mhead, mtail, d - 1)
                    if mstamp[q] == sid and mdist[q] < d:
                        s -= nw + lw * (d - mdist[q])
                if tw > 0.0:
                    for j in range(pos.shape[0]):
                        t = target[j]
                        if j != k and t >= 0 and not out[j]:
                            s -= tw * _falloff(r - t // W, c - t % W, tr)
                if s > best_s:
                    best, best_s = q, s
            tail = _push_neighbours(known, visited, q, stamp, depth, queue, tail, sid)
        return best

    @njit()
    def _first_move(known, visited, r0, c0, goal, k, pos, avoid, stamp, queue, first, sid):
        """The first move of a shortest path from ``(r0, c0)`` to ``goal`` over cells not known to
        be obstacles (with ``avoid``, not through a mate either); -1: no such path."""
        H, W = known.shape
        stamp[r0 * W + c0] = sid
        head, tail = 0, 0
        for a in range(4):
            rr, cc = r0 + window.MOVES_NP[a, 0], c0 + window.MOVES_NP[a, 1]
            if 0 <= rr < H and 0 <= cc < W and cell_class(known, visited, rr, cc, H, W) != 0:
                nb = rr * W + cc
                if avoid and nb != goal and _occupied(rr, cc, k, pos):
                    continue
                if stamp[nb] != sid:
                    stamp[nb] = sid
                    first[nb] = a
                    queue[tail] = nb
                    tail += 1
        while head < tail:
            q = queue[head]
            head += 1
            if q == goal:
                return first[q]
            r, c = q // W, q % W
            for a in range(4):
                rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
                if 0 <= rr < H and 0 <= cc < W:
                    nb = rr * W + cc
                    if stamp[nb] == sid or cell_class(known, visited, rr, cc, H, W) == 0:
                        continue
                    if avoid and nb != goal and _occupied(rr, cc, k, pos):
                        continue
                    stamp[nb] = sid
                    first[nb] = first[q]
                    queue[tail] = nb
                    tail += 1
        return -1

    @njit()
    def _path_move(known, visited, r, c, goal, k, pos, sc):
        stamp, queue, aux, sid = sc[0], sc[1], sc[2], sc[3]
        sid[0] += 1
        a = _first_move(known, visited, r, c, goal, k, pos, True, stamp, queue, aux, sid[0])
        if a < 0:
            sid[0] += 1
            a = _first_move(known, visited, r, c, goal, k, pos, False, stamp, queue, aux, sid[0])
        return a

    @njit()
    def _stay(known, visited, r, c, k, pos):
        """A move that keeps the robot in place: into the edge or a known obstacle, else a mate."""
        H, W = known.shape
        for a in range(4):
            rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
            if cell_class(known, visited, rr, cc, H, W) == 0:
                return a
        for a in range(4):
            if _occupied(r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1], k, pos):
                return a
        return 0

    @njit()
    def _act(known, visited, k, pos, out, base, state, w, R, p, sc):
        """The move of robot ``k`` of one team (steps 1-3 of the module docstring); updates its
        row of ``state`` (``[STATE_ROWS, K]``: heading, target, last cell, still, standoffs, leaving)."""
        H, W = known.shape
        r, c = pos[k, 0], pos[k, 1]
        cell = r * W + c
        if state[2, k] == cell:
            state[3, k] += 1
        else:
            state[3, k] = 0
        state[2, k] = cell
        if state[3, k] >= STUCK_STEPS:  # a standoff: a free neighbour, a different one each time
            n = 0
            for a in range(4):
                rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
                if cell_class(known, visited, rr, cc, H, W) != 0 and not _occupied(rr, cc, k, pos):
                    n += 1
            if n > 0:
                pick = (state[4, k] + k) % n
                state[4, k] += 1
                state[3, k] = 0
                for a in range(4):
                    rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
                    if cell_class(known, visited, rr, cc, H, W) != 0 and not _occupied(rr, cc, k, pos):
                        if pick == 0:
                            return a
                        pick -= 1
        nb = (2 * R + 1) * (R + 1) * 3 + 1
        lw, lr = p[5], max(p[6], 1.0)
        best_a, best = -1, -1e300
        t = state[1, k]
        if state[5, k] and (t < 0 or t == cell or not _to_cover(known, visited, t, W)):
            state[5, k] = 0  # the journey away from a crowd is over
        if p[7] > 0.0 and not state[5, k]:  # a mate with a lower index too near: leave the area to it
            for j in range(k):
                if not out[j] and (pos[j, 0] - r) ** 2 + (pos[j, 1] - c) ** 2 < p[7] * p[7]:
                    state[5, k] = 1
                    state[1, k] = -1
                    break
        for a in range(0 if state[5, k] else 4):
            rr, cc = r + window.MOVES_NP[a, 0], c + window.MOVES_NP[a, 1]
            cl = cell_class(known, visited, rr, cc, H, W)
            if (cl == 1 or cl == 3) and not _occupied(rr, cc, k, pos):
                s = score_at(known, visited, rr, cc, window.MOVES_NP[a, 0], window.MOVES_NP[a, 1], H, W, w, 0, R)
                if a == state[0, k]:
                    s += w[nb - 1]
                if lw != 0.0:
                    s -= lw * _mates_near(rr, cc, k, pos, out, lr)
                if s > best:
                    best_a, best = a, s
        if best_a >= 0:
            return best_a
        stamp, queue, aux, sid = sc[0], sc[1], sc[2], sc[3]
        for _ in range(2):  # a stale target (covered, reached, walled in) is replaced once
            t = state[1, k]
            if t < 0 or t == cell or not _to_cover(known, visited, t, W):
                sid[0] += 1
                t = _choose_target(known, visited, r, c, k, pos, out, state[1], p, stamp, queue, aux, sid[0],
                                   sc[4], sc[5], sc[6])
                state[1, k] = t
            if t < 0:
                break
            a = _path_move(known, visited, r, c, t, k, pos, sc)
            if a >= 0:
                return a
            state[1, k] = -1
        home = base[k, 0] * W + base[k, 1]
        if cell != home:
            a = _path_move(known, visited, r, c, home, k, pos, sc)
            if a >= 0:
                return a
        return _stay(known, visited, r, c, k, pos)

    @njit()
    def _one_team(codes, pos, out, base, state, w, R, p0, scale, actions):
        """The moves of one team's robots (``codes`` ``[1 or K, H, W]``; see :func:`_team_actions`)."""
        K, H, W = pos.shape[0], codes.shape[1], codes.shape[2]
        p = p0.copy()
        if scale != 1.0:  # radii in units of the robot's share of the map (scaled_weights)
            for i in PER_CELL:
                p[i] = p0[i] / scale
            for i in SCALED_RADII:
                p[i] = p0[i] * scale
        sc = (np.zeros(H * W, dtype=np.int64), np.empty(H * W, dtype=np.int64), np.empty(H * W, dtype=np.int64),
              np.zeros(1, dtype=np.int64), np.zeros(H * W, dtype=np.int64), np.empty(H * W, dtype=np.int64),
              np.empty(H * W, dtype=np.int64))
        known = np.empty((H, W), dtype=np.int8)
        visited = np.empty((H, W), dtype=np.bool_)
        converted = -1
        for k in range(K):
            if out[k]:
                actions[k] = 0
                continue
            row = 0 if codes.shape[0] == 1 else k
            if row != converted:  # the robot's known map as (known, visited)
                for i in range(H):
                    for j in range(W):
                        v = codes[row, i, j]
                        visited[i, j] = v == VISITED
                        known[i, j] = FREE if v == VISITED else v
                converted = row
            a = _act(known, visited, k, pos, out, base, state, w, R, p, sc)
            actions[k] = a
            state[0, k] = a

    @njit(parallel=True)
    def _team_actions(codes, pos, out, base, state, w, R, p, scale, actions):
        """``actions[b, k]``: the move of robot ``k`` of team ``b`` (``codes`` int8 ``[B, 1 or K, H, W]``:
        the team's known map with VISITED, or each robot's; ``state`` ``[B, STATE_ROWS, K]``, updated;
        ``scale`` float64 ``[B]``: each team's length unit, 1.0 = cells)."""
        for b in kernels.numba.prange(codes.shape[0]):
            _one_team(codes[b], pos[b], out[b], base[b], state[b], w, R, p, scale[b], actions[b])


def _need_numba() -> None:
    if kernels.numba is None:
        raise RuntimeError("the team window policy is compiled by numba, which is not installed")


class TeamWindowPolicy(TensorDictModuleBase):
    """The learned team explorer over a :class:`permqn.envs.team.TeamEnv` step (built with
    ``include_known_map=True``): reads ``("agents", "known_map")``, ``"position"``, ``"base"``,
    ``"out"`` and ``"team_step_count"`` (0 marks a new episode: the robots' state is reset), writes
    ``("agents", "action")``. Each robot reads its own known map (the team's with full
    communication).

    Args:
        weights: the window scorer's weights (its first block and heading weight are used).
        radius: the window radius R.
        params: the team weights (:data:`PARAM_NAMES`).
        shared: the robots of a team share one known map (full communication: read robot 0's);
            ``None``: check every step.
        units: the units of the team weights (:data:`UNITS`): ``cells``, or ``share`` (lengths
            in units of one robot's share of the map, fixed per episode from the known map at its
            first step).
        by_robots: team weights for larger teams, ``(min_robots, params, units)`` each: a team of
            K robots uses the row with the largest ``min_robots <= K`` (``params`` and ``units``
            when there is none). One policy still runs any K; the rows let a team size the base
            weights were not fitted for have weights of its own (:func:`with_rows`).
    """

    reads_observation = False

    def __init__(self, weights: torch.Tensor, radius: int, params, shared: bool | None = None, units: str = "cells",
                 by_robots=()):
        super().__init__()
        self.shared = shared
        self.units = check_units(units)
        self.by_robots = check_rows(by_robots)
        self._scale = np.ones(0)
        _need_numba()
        self.in_keys = [("agents", "known_map"), ("agents", "position"), ("agents", "base"), ("agents", "out"),
                        "team_step_count"]
        self.out_keys = [("agents", "action")]
        self.radius = int(radius)
        self._w = window.check_weights(weights, self.radius)
        self.params = check_params(params)
        self._state = np.zeros((0, STATE_ROWS, 0), dtype=np.int64)

    def row(self, robots: int) -> tuple[np.ndarray, str]:
        """``(params, units)`` a team of ``robots`` robots uses (see ``by_robots``)."""
        return select_row(self.params, self.units, self.by_robots, robots)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        a = td.get("agents")
        if "known_map" not in a.keys():
            raise KeyError("the team window policy reads ('agents', 'known_map'): build the TeamEnv with "
                           "include_known_map=True")
        known = a.get("known_map").to("cpu", torch.int8)
        B, K = known.shape[:2]
        codes = known.numpy()
        if K > 1 and (self.shared if self.shared is not None else bool((known == known[:, :1]).all())):
            codes = codes[:, :1]  # full communication: one map per team
        codes = np.ascontiguousarray(codes)
        pos = np.ascontiguousarray(a.get("position").to("cpu", torch.int64).numpy())
        base = np.ascontiguousarray(a.get("base").to("cpu", torch.int64).numpy())
        out = np.ascontiguousarray(a.get("out").reshape(B, K).cpu().numpy())
        new = td.get("team_step_count").reshape(B).cpu().numpy() == 0
        params, units = self.row(K)
        if self._state.shape[0] != B or self._state.shape[2] != K:
            self._state = np.zeros((B, STATE_ROWS, K), dtype=np.int64)
            self._state[:, 1:3] = -1
            self._scale = np.ones(B)
            new = np.ones(B, dtype=bool)
        if new.any():
            self._state[new] = 0
            self._state[new, 1:3] = -1
            self._scale[new] = share_scale(known[torch.from_numpy(new), 0], K) if units == "share" else 1.0
        actions = np.empty((B, K), dtype=np.int64)
        _team_actions(codes, pos, out, base, self._state, self._w, self.radius, params, self._scale, actions)
        td.set(("agents", "action"), torch.as_tensor(actions, device=a.get("position").device))
        return td


def check_units(units: str) -> str:
    """``units`` if it is one of :data:`UNITS` (else a ValueError naming them)."""
    if units not in UNITS:
        raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    return units


def check_rows(rows) -> tuple:
    """``by_robots`` rows as ``((min_robots, params, units), ...)`` sorted by ``min_robots``
    (ValueErrors name a team size below 2, a repeated one, bad weights or units). Rows may be
    tuples or the checkpoint's dicts (``min_robots``, ``params``, ``units``)."""
    out = []
    for r in rows:
        k, p, u = (r["min_robots"], r["params"], r.get("units", "cells")) if isinstance(r, dict) else r
        if int(k) < 2:
            raise ValueError(f"by_robots: min_robots must be >= 2 (a row below applies to every team), got {k}")
        out.append((int(k), check_params(p), check_units(u)))
    out.sort(key=lambda r: r[0])
    if len({r[0] for r in out}) != len(out):
        raise ValueError(f"by_robots: each min_robots once, got {[r[0] for r in out]}")
    return tuple(out)


def select_row(params, units: str, rows, robots: int) -> tuple[np.ndarray, str]:
    """``(params, units)`` of the row of ``rows`` (:func:`check_rows`) with the largest
    ``min_robots <= robots``; the base ``params`` and ``units`` when there is none (as given:
    the policy calls it every step with weights it has checked once)."""
    for k, p, u in rows:
        if int(robots) >= k:
            params, units = p, u
    return params, units


def with_rows(ckpt: dict, params, units: str, min_robots: int) -> dict:
    """A copy of team checkpoint ``ckpt`` whose teams of ``min_robots`` robots or more use
    ``params`` in ``units`` (rows of ``ckpt`` from ``min_robots`` up are replaced; smaller teams keep
    what ``ckpt`` gives them)."""
    rows = [r for r in check_rows(ckpt.get("by_robots", ())) if r[0] < int(min_robots)]
    rows.append((int(min_robots), check_params(params), check_units(units)))
    out = dict(ckpt)
    out["by_robots"] = rows_to_checkpoint(check_rows(rows))
    return out


def rows_to_checkpoint(rows) -> list:
    """``by_robots`` rows as a checkpoint stores them (plain dicts of tensors, ints and strings)."""
    return [{"min_robots": int(k), "params": torch.as_tensor(p).clone(), "units": str(u)} for k, p, u in rows]


def share_scale(codes: torch.Tensor, robots: int) -> np.ndarray:
    """``L`` of :data:`UNITS` ``share`` per map of ``codes`` (int8 ``[n, H, W]`` known maps):
    ``sqrt(area / robots) / SHARE_REF``, ``area`` the cells not known as obstacles (float64 ``[n]``)."""
    area = (codes != OBSTACLE).flatten(1).sum(1).double().clamp(min=1)
    return (area / int(robots)).sqrt().div(SHARE_REF).numpy()


def to_checkpoint(weights: torch.Tensor, radius: int, params, train: dict, history: list, units: str = "cells") -> dict:
    """A ``kind: team-window`` checkpoint (plain tensors and numbers: loads with ``weights_only=True``)."""
    return {"kind": KIND, "radius": int(radius), "weights": torch.as_tensor(weights, dtype=torch.float64).clone(),
            "params": torch.as_tensor(check_params(params)).clone(), "param_names": list(PARAM_NAMES),
            "units": str(units), "train": dict(train), "history": list(history)}


def policy_from_checkpoint(ckpt: dict, path: Path) -> Callable:
    """``make_policy(env)`` for a ``kind: team-window`` checkpoint (used by ``eval.py --robots``)."""
    try:
        radius = int(ckpt["radius"])
        weights = torch.as_tensor(ckpt["weights"], dtype=torch.float64)
        window.check_weights(weights, radius)
        params = check_params(ckpt["params"])
        units = check_units(ckpt.get("units", "cells"))
        rows = check_rows(ckpt.get("by_robots", ()))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"team-window checkpoint is malformed ({e})") from None
    if kernels.numba is None:
        raise InputError(path, "a team-window checkpoint runs on compiled kernels: install numba (pip install numba)")
    return lambda env: TeamWindowPolicy(weights, radius, params, shared=getattr(env, "comm_range", 0) is None,
                                        units=units, by_robots=rows)


def makespan_ratios(env, policy, seed: int) -> np.ndarray:
    """Run one greedy episode per team of ``env`` (a :class:`permqn.envs.team.TeamEnv` with
    ``include_known_map``) after a reset seeded ``seed`` (the same maps and bases for the same
    seed), and return each team's makespan ratio (float64 ``[B]``; a team that did not cover its
    map counts its steps plus two per cell left, split over the K robots): the ES objective."""
    env.set_seed(int(seed))
    td = env.reset()
    for _ in range(int(env.world.max_steps.max()) + 1):
        td = env.fast_step(policy(td).get(("agents", "action")), observation=False)
        if bool(td["done"].all()):
            break
    K = env.K
    n_free = td["n_free"].reshape(-1).double()
    makespan = td["makespan"].reshape(-1).double()
    left = n_free - td["n_visited"].reshape(-1).double()
    steps = td["team_step_count"].reshape(-1).double() + 2.0 * left / K
    m = torch.where(makespan >= 0, makespan, steps)
    return (m / ((n_free - 1).clamp(min=1) / K)).numpy()


def far_target(codes: np.ndarray, positions, k: int, targets, params, out=None) -> int:
    """Step 2's choice for robot ``k`` of one team, as the policy makes it: ``codes`` its known map
    (int8 ``[H, W]`` cell codes with VISITED), ``positions`` every robot's cell ``[K, 2]``,
    ``targets`` every robot's far target (flat cells, -1 none; robot ``k``'s own is ignored),
    ``out`` which robots are out (default none). Returns the flat cell (-1: nothing to cover)."""
    _need_numba()
    codes = np.asarray(codes, dtype=np.int8)
    H, W = codes.shape
    visited = codes == VISITED
    known = np.where(visited, np.int8(FREE), codes).astype(np.int8)
    pos = np.ascontiguousarray(positions, dtype=np.int64).reshape(-1, 2)
    tgt = np.ascontiguousarray(targets, dtype=np.int64).reshape(-1)
    gone = np.zeros(pos.shape[0], dtype=np.bool_) if out is None else np.asarray(out, dtype=np.bool_)
    stamp, queue, depth = (np.zeros(H * W, dtype=np.int64), np.empty(H * W, dtype=np.int64),
                           np.empty(H * W, dtype=np.int64))
    return int(_choose_target(known, visited, int(pos[k, 0]), int(pos[k, 1]), int(k), pos, gone, tgt,
                              check_params(params), stamp, queue, depth, 1, np.zeros(H * W, dtype=np.int64),
                              np.empty(H * W, dtype=np.int64), np.empty(H * W, dtype=np.int64)))
