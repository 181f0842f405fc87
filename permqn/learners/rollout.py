"""A rollout teacher: one step of policy improvement over a Warnsdorff-like planner.

The guide-restricted student of ``configs/dqn-guided.yaml`` picks one of the guide's moves (the first
moves of the shortest known paths to the nearest unknown or unvisited cell). Imitating Warnsdorff's
tie-break makes it as good as Warnsdorff and no better. This teacher instead *tries* every
candidate: for each robot with two or more guide moves, and each of them, it simulates the rest of
the episode on the robot's true map, taking that move first and then following the base planner,
and labels the moves whose completion takes the fewest steps. That is the rollout algorithm
(Bertsekas' one-step lookahead over a base policy): the rollout policy is never worse than its base
in the simulated world. The simulation reads the true map, so the teacher is privileged; the
student sees only its own observation and learns which choice tends to pay off.

The base planner of the rollouts (ours, in one compiled kernel): an adjacent cell still to cover
(unknown, or known free and unvisited) is taken at once, the one with the fewest such neighbours of
its own first (Warnsdorff's rule, as :class:`permqn.planners.classical.WarnsdorffPolicy`), then the current
heading, then action order; otherwise the first move, in action order, of a shortest known path to
the nearest such cell (:func:`permqn.world.kernels.nearest_moves`' search). The simulated world is the
env's: a move into an obstacle or off the map bumps (and marks a known obstacle), a move visits, the
forward sensor marks up to ``sensor_range`` cells ahead and stops at the first obstacle, every
action costs one unit of energy. A rollout that runs out of energy before covering everything
costs its steps plus ``2 x`` the cells it left.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from permqn.world import kernels
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN

if kernels.numba is not None:
    _nearest = kernels.nearest_moves_np
    _move = kernels.simulate_move

    @kernels.njit()
    def _is_open(known, visited, r, c, H, W):
        return 0 <= r < H and 0 <= c < W and not visited[r, c] and (known[r, c] == UNKNOWN or known[r, c] == FREE)

    @kernels.njit()
    def _walk_scratch(H, W):
        """The scratch arrays of one simulated robot on an ``H x W`` map: its ``known`` and ``visited``
        copies, and ``p1``, ``mv``, ``dist`` for :func:`_base_move`'s search."""
        return (np.empty((H, W), dtype=np.int8), np.empty((H, W), dtype=np.bool_), np.empty((1, 2), dtype=np.int64),
                np.empty((1, 4), dtype=np.bool_), np.empty(1, dtype=np.int64))

    @kernels.njit()
    def _base_move(known, visited, r, c, heading, moves, p1, mv, dist):
        """The rollout base planner's move at ``(r, c)`` (module docstring): the adjacent open cell
        with the fewest open neighbours, then the heading, then action order; else the first move,
        in action order, of a shortest known path to the nearest open cell; -1 when none is left.
        ``p1``, ``mv``, ``dist``: scratch arrays of :func:`permqn.world.kernels.nearest_moves_np`."""
        H, W = known.shape
        a, best = -1, 1 << 30
        for q in range(4):
            rr, cc = r + moves[q, 0], c + moves[q, 1]
            if _is_open(known, visited, rr, cc, H, W):
                on = 0
                for e in range(4):
                    if _is_open(known, visited, rr + moves[e, 0], cc + moves[e, 1], H, W):
                        on += 1
                key = 2 * on + (1 if q != heading else 0)
                if key < best:
                    a, best = q, key
        if a < 0:
            p1[0, 0], p1[0, 1] = r, c
            _nearest(known.reshape(1, H, W), visited.reshape(1, H, W), p1, mv, dist)
            for q in range(4):
                if mv[0, q]:
                    return q
        return a

    @kernels.njit()
    def _rollout_costs(obstacle, known0, visited0, pos0, heading0, remaining0, energy0, first, sensor_range, moves,
                       robot, out):
        """``out[j]``: the steps rollout ``j`` needs to cover every cell left, starting with the move
        ``first[j]`` from the state of robot ``robot[j]`` (its true ``obstacle`` map, ``known0`` /
        ``visited0``, ``pos0``, ``heading0``, ``remaining0`` cells to cover, ``energy0`` left)."""
        n = first.shape[0]
        _, H, W = obstacle.shape
        known, visited, p1, mv, dist = _walk_scratch(H, W)
        for j in range(n):
            b = robot[j]
            known[:, :] = known0[b]
            visited[:, :] = visited0[b]
            r, c = pos0[b, 0], pos0[b, 1]
            heading = heading0[b]
            remaining = remaining0[b]
            energy = energy0[b]
            steps = 0
            while remaining > 0 and steps < energy:
                if steps == 0:
                    a = first[j]
                else:
                    a = _base_move(known, visited, r, c, heading, moves, p1, mv, dist)
                    if a < 0:  # nothing reachable left to cover
                        break
                steps += 1
                heading = a
                r, c, gained = _move(obstacle[b], known, visited, r, c, a, sensor_range, moves)
                remaining -= gained
            out[j] = steps + 2 * remaining


    @kernels.njit()
    def _base_choice(known, visited, pos, heading, cand, moves, out):
        """Per robot, the base planner's pick among its candidate moves ``cand`` ``[B, 4]``: the
        target cell with the fewest open neighbours, then the heading, then action order (-1: none)."""
        B, H, W = known.shape
        for b in range(B):
            a_best, best = -1, 1 << 30
            r, c = pos[b, 0], pos[b, 1]
            for q in range(4):
                if not cand[b, q]:
                    continue
                rr, cc = r + moves[q, 0], c + moves[q, 1]
                on = 0
                for e in range(4):
                    if _is_open(known[b], visited[b], rr + moves[e, 0], cc + moves[e, 1], H, W):
                        on += 1
                key = 2 * on + (1 if q != heading[b] else 0)
                if key < best:
                    a_best, best = q, key
            out[b] = a_best


def base_choice(world, cand: torch.Tensor) -> torch.Tensor:
    """The rollout base planner's pick (long ``[B]``, -1 where ``cand`` is empty) among ``cand``."""
    _need_numba()
    w = world
    out = np.empty(w.B, dtype=np.int64)
    _base_choice(w.known.numpy(), w.visited.numpy(), w.pos.numpy(), w.heading.numpy(),
                 np.ascontiguousarray(cand.numpy()), w.moves_np, out)
    return torch.from_numpy(out)


def _need_numba() -> None:
    if kernels.numba is None:
        raise RuntimeError("the rollout teacher's simulator is compiled by numba, which is not installed")


def rollout_costs(world, robots: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """Steps (long ``[n]``) to cover what robot ``robots[j]`` of ``world`` (a CPU
    :class:`permqn.world.core.World`) has left when it moves ``first[j]`` now and then follows the
    rollout base planner (see the module docstring) on its true map."""
    _need_numba()
    w = world
    out = np.empty(len(first), dtype=np.int64)
    remaining = (w.n_free - w.n_visited).numpy()
    energy = torch.floor(w.energy).long().numpy()
    _rollout_costs(w.obstacle.numpy(), w.known.numpy(), w.visited.numpy(), w.pos.numpy(), w.heading.numpy(),
                   remaining, energy, np.ascontiguousarray(first.numpy(), dtype=np.int64), w.sensor_range,
                   w.moves_np, np.ascontiguousarray(robots.numpy(), dtype=np.int64), out)
    return torch.from_numpy(out)


def sampled_rollout_costs(world, robots: torch.Tensor, first: torch.Tensor, samples: int,
                          gen: torch.Generator) -> torch.Tensor:
    """:func:`rollout_costs` averaged (float ``[n]``) over ``samples`` completions of what robot
    ``robots[j]`` has not seen: each unknown cell inside its map an obstacle with the probability
    it has measured (the share of obstacles among its known cells inside the map), the known cells
    as it knows them, the coverable cells those of the sampled map reachable from it. Nothing of the
    true map is read: the choice is the best in expectation under an independent-cell prior (the
    generated maps' own), so a student can learn it from what it sees."""
    _need_numba()
    w = world
    uniq, inv = torch.unique(robots, return_inverse=True)
    known, visited, inside = w.known[uniq], w.visited[uniq], w.inside[uniq]
    n_known = (inside & (known != UNKNOWN)).flatten(1).sum(1).clamp(min=1)
    rho = ((inside & (known == OBSTACLE)).flatten(1).sum(1).float() / n_known.float())
    S, U = int(samples), len(uniq)
    unknown = (inside & (known == UNKNOWN)).repeat(S, 1, 1)
    draw = torch.rand(unknown.shape, generator=gen) < rho.repeat(S)[:, None, None]
    obstacle = (~inside | (known == OBSTACLE)).repeat(S, 1, 1) | (unknown & draw)
    pos = w.pos[uniq].repeat(S, 1)
    start = (pos[:, 0] * w.W + pos[:, 1]).numpy()
    _, n_free = kernels.label_cover(obstacle.numpy(), start)
    remaining = torch.from_numpy(n_free) - w.n_visited[uniq].repeat(S)
    out = np.empty(S * len(first), dtype=np.int64)
    energy = torch.floor(w.energy[uniq]).long().repeat(S)
    rows = (torch.arange(S)[:, None] * U + inv[None, :]).reshape(-1)  # sample s of robot j's state
    _rollout_costs(obstacle.numpy(), known.repeat(S, 1, 1).numpy(), visited.repeat(S, 1, 1).numpy(),
                   pos.numpy(), w.heading[uniq].repeat(S).numpy(), remaining.numpy(), energy.numpy(),
                   np.ascontiguousarray(first.repeat(S).numpy(), dtype=np.int64), w.sensor_range, w.moves_np,
                   np.ascontiguousarray(rows.numpy(), dtype=np.int64), out)
    return torch.from_numpy(out).view(S, len(first)).float().mean(0)


def _tie_costs(world, samples: int, gen: torch.Generator):
    """``(moves, tie, robots, first, cost)``: the guide's moves (bool ``[B, 4]``), the robots with two
    or more (``tie``), and for each of their candidate moves (``robots[j]``, ``first[j]``) the rollout
    cost (float; :func:`sampled_rollout_costs` with ``samples`` > 0, else :func:`rollout_costs`).
    ``robots`` etc. are empty where no robot ties."""
    moves, _ = kernels.nearest_moves(world.known, world.visited, world.pos)
    tie = moves.sum(-1) >= 2
    robots, first = (moves & tie[:, None]).nonzero(as_tuple=True)
    if len(first) == 0:
        cost = torch.zeros(0)
    elif samples > 0:
        cost = sampled_rollout_costs(world, robots, first, samples, gen)
    else:
        cost = rollout_costs(world, robots, first).float()
    return moves, tie, robots, first, cost


def rollout_teacher(every: int = 1, margin: float = -1, samples: int = 0, seed: int = 0):
    """``teach(env, td) -> (moves, flag)`` for :func:`permqn.learners.imitation.dagger`: at a robot with
    two or more guide moves, the guide moves whose rollout (:func:`rollout_costs`) is shortest; at
    one with a single guide move, that move; none where nothing is left. With ``every`` > 1 only
    every ``every``-th call runs rollouts (the others label all guide moves of a tie as equally
    good and are not flagged). With ``margin`` >= 0 a tie is labelled with the base planner's own
    pick (:func:`base_choice`, Warnsdorff's rule) unless a rollout beats that pick's by more than
    ``margin`` steps: the student then learns the planner's rule and only the decisive exceptions.
    With ``samples`` > 0 the rollouts run on that many sampled completions of the robot's
    unknown cells (:func:`sampled_rollout_costs`, not privileged) instead of its true map.
    ``flag`` marks the rollout-labelled ties."""
    calls = [0]
    gen = torch.Generator().manual_seed(int(seed))

    def teach(env, td):
        w = env.world
        B = env.B
        calls[0] += 1
        if (calls[0] - 1) % max(1, every) == 0:
            moves, tie, robots, first, cost = _tie_costs(w, samples, gen)
        else:
            moves, _ = kernels.nearest_moves(w.known, w.visited, w.pos)
            tie = torch.zeros(B, dtype=torch.bool)
        labels = moves.clone()
        flag = torch.zeros(B, dtype=torch.bool)
        if bool(tie.any()):
            best = torch.full((B,), float("inf")).scatter_reduce(0, robots, cost, "amin")
            labels[tie] = False
            keep = cost == best[robots]
            if margin >= 0:  # the base pick stands unless the best rollout beats it by more than margin
                pick = base_choice(w, moves & tie[:, None])
                mine = robots[first == pick[robots]]
                own = torch.full((B,), -1.0)
                own[mine] = cost[first == pick[robots]]
                stands = own[robots] - best[robots] <= margin
                keep = torch.where(stands, first == pick[robots], keep)
            labels[robots[keep], first[keep]] = True
            flag = tie
        n_actions = env.missions.n_actions
        if labels.shape[1] < n_actions:
            labels = torch.nn.functional.pad(labels, (0, n_actions - labels.shape[1]))
        return labels, flag

    return teach


def rollout_cost_teacher(samples: int = 0, seed: int = 0):
    """``teach(env, td) -> (costs, flag)`` for :func:`permqn.learners.imitation.dagger`'s regression
    form: at a robot with two or more guide moves, float ``costs[b, a]`` is the rollout cost of each
    guide move ``a`` (:func:`rollout_costs` on the true map, or :func:`sampled_rollout_costs` with
    ``samples`` > 0) minus the mean over that robot's guide moves; NaN elsewhere (no label).
    ``flag`` marks the labelled robots.

    Why a regression: a privileged label "this move was best" depends on cells the robot has not
    seen, and a classifier fitted to it learns how often a move is best, not by how much. Fitted by
    least squares to the true map's costs, the student learns the *expected* cost difference given
    what it sees, the quantity a one-step lookahead over the base planner needs (the conditional
    mean over the training maps), and the unseen cells only add noise that averages out."""
    gen = torch.Generator().manual_seed(int(seed))

    def teach(env, td):
        B = env.B
        moves, tie, robots, first, cost = _tie_costs(env.world, samples, gen)
        costs = torch.full((B, env.missions.n_actions), float("nan"))
        if bool(tie.any()):
            mean = torch.zeros(B).index_add_(0, robots, cost) / moves.sum(-1).clamp(min=1).float()
            costs[robots, first] = cost - mean[robots]
        return costs, tie

    return teach


# ----------------------------------------------------------------------------------------------
# Rollouts at the level of regions
# ----------------------------------------------------------------------------------------------

if kernels.numba is not None:

    @kernels.njit()
    def _plan_to_core(known, visited, r, c, r0, r1, c0, c1, parent, queue, path):
        """The explorer's reaching path (:class:`permqn.envs.regions.RegionExplorer`, through
        :func:`permqn.world.search.shortest_path`): breadth-first over cells not known to be
        obstacles, neighbours in action order, stopping at the first open cell of the core
        ``r0 <= row < r1, c0 <= col < c1`` it discovers. Writes the cells after the start into
        ``path`` (first step first) and returns their number (0: no such cell reachable)."""
        H, W = known.shape
        parent[:] = -2
        start = r * W + c
        parent[start] = -1
        head, tail = 0, 1
        queue[0] = start
        while head < tail:
            cell = queue[head]
            head += 1
            cr, cc = cell // W, cell % W
            for j in range(4):
                if j == 0:
                    if cr == 0:
                        continue
                    nb = cell - W
                elif j == 1:
                    if cr == H - 1:
                        continue
                    nb = cell + W
                elif j == 2:
                    if cc == 0:
                        continue
                    nb = cell - 1
                else:
                    if cc == W - 1:
                        continue
                    nb = cell + 1
                if parent[nb] != -2:
                    continue
                nr, nc = nb // W, nb % W
                if known[nr, nc] == OBSTACLE:
                    continue
                parent[nb] = cell
                if r0 <= nr < r1 and c0 <= nc < c1 and not visited[nr, nc]:
                    n = 0
                    q = nb
                    while q != start:
                        n += 1
                        q = parent[q]
                    q = nb
                    for t in range(n - 1, -1, -1):
                        path[t] = q
                        q = parent[q]
                    return n
                queue[tail] = nb
                tail += 1
        return 0

    @kernels.njit()
    def _region_rollout_costs(obstacle, known0, visited0, pos0, heading0, remaining0, energy0, robot, bounds,
                              step_cap, sensor_range, moves, out):
        """``out[j]``: the steps robot ``robot[j]`` needs to cover every cell left when its next macro
        step targets the region of core ``bounds[j] = (r0, r1, c0, c1)`` and it then follows the
        rollout base planner (Warnsdorff's rule, which is what the nearest region decides at every
        later decision). The macro step's reaching phase is the explorer's: a planned shortest path
        to the core's nearest open cell, followed while its next cell is adjacent and not an
        obstacle and its end still open; it ends when an open cell of the core is adjacent (the
        robot works on from there by the base planner's rule), when the core holds no open cell,
        when the path breaks, or after ``step_cap`` steps."""
        n = robot.shape[0]
        _, H, W = obstacle.shape
        known, visited, p1, mv, dist = _walk_scratch(H, W)
        parent = np.empty(H * W, dtype=np.int64)
        queue = np.empty(H * W, dtype=np.int64)
        path = np.empty(H * W, dtype=np.int64)
        for j in range(n):
            b = robot[j]
            r0, r1, c0, c1 = bounds[j, 0], bounds[j, 1], bounds[j, 2], bounds[j, 3]
            known[:, :] = known0[b]
            visited[:, :] = visited0[b]
            r, c = pos0[b, 0], pos0[b, 1]
            heading = heading0[b]
            remaining = remaining0[b]
            energy = energy0[b]
            steps = 0
            reaching = True
            length, at = 0, 0
            while remaining > 0 and steps < energy:
                a = -1
                if reaching and steps < step_cap:
                    core_open = False
                    for rr in range(r0, r1):
                        for cc in range(c0, c1):
                            if _is_open(known, visited, rr, cc, H, W):
                                core_open = True
                    adjacent = False
                    for q in range(4):
                        rr, cc = r + moves[q, 0], c + moves[q, 1]
                        if r0 <= rr < r1 and c0 <= cc < c1 and _is_open(known, visited, rr, cc, H, W):
                            adjacent = True
                    if core_open and not adjacent:
                        cell = r * W + c
                        if length > 0:  # follow the plan while it holds
                            if path[at] == cell:
                                at += 1
                            if at < length:
                                nxt, end = path[at], path[length - 1]
                                near = abs(nxt - cell) == W or (abs(nxt - cell) == 1 and nxt // W == r)
                                if near and known[nxt // W, nxt % W] != OBSTACLE and _is_open(
                                        known, visited, end // W, end % W, H, W):
                                    a = 0
                        else:
                            length = _plan_to_core(known, visited, r, c, r0, r1, c0, c1, parent, queue, path)
                            at = 0
                            if length > 0:
                                a = 0
                        if a == 0:
                            nxt = path[at]
                            dr, dc = nxt // W - r, nxt % W - c
                            for q in range(4):
                                if moves[q, 0] == dr and moves[q, 1] == dc:
                                    a = q
                    if a < 0:
                        reaching = False
                if a < 0:
                    reaching = False
                    a = _base_move(known, visited, r, c, heading, moves, p1, mv, dist)
                    if a < 0:
                        break
                steps += 1
                heading = a
                r, c, gained = _move(obstacle[b], known, visited, r, c, a, sensor_range, moves)
                remaining -= gained
            out[j] = steps + 2 * remaining


def region_rollout_costs(world, robots: Sequence[int], bounds: np.ndarray, step_cap: int,
                         optimistic: bool = False) -> np.ndarray:
    """Steps (long ``[n]``) to cover what robot ``robots[j]`` of ``world`` (a CPU
    :class:`permqn.world.core.World`) has left when its next macro step targets the region of core
    ``bounds[j] = (r0, r1, c0, c1)`` and it then follows Warnsdorff's rule, on its true map: the
    privileged value of each region choice (a one-step lookahead over the nearest-region rule).
    With ``optimistic`` the rollouts run on the robot's known map with every unknown cell inside
    the map free instead (nothing of the true map is read; the cells to cover are those of that
    completion reachable from the robot)."""
    _need_numba()
    w = world
    out = np.empty(len(robots), dtype=np.int64)
    energy = torch.floor(w.energy).long().numpy()
    if optimistic:
        obstacle = (~w.inside | (w.known == OBSTACLE)).numpy()
        start = (w.pos[:, 0] * w.W + w.pos[:, 1]).numpy()
        _, n_free = kernels.label_cover(obstacle, start)
        remaining = (torch.from_numpy(n_free) - w.n_visited).numpy()
    else:
        obstacle = w.obstacle.numpy()
        remaining = (w.n_free - w.n_visited).numpy()
    _region_rollout_costs(obstacle, w.known.numpy(), w.visited.numpy(), w.pos.numpy(), w.heading.numpy(),
                          remaining, energy, np.asarray(robots, dtype=np.int64),
                          np.ascontiguousarray(bounds, dtype=np.int64), int(step_cap), w.sensor_range, w.moves_np, out)
    return out
