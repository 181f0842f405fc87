"""The known-map optimum: a near-shortest walk that covers every coverable cell of a known map.

A robot that is given the true map covers it best by an *open-path travelling-salesman tour*: visit
every coverable cell once, starting at the base and ending anywhere, where the distance between two
cells is the length of the shortest 4-connected path between them over free cells (walking from one
tour cell to the next along such a path). That tour, walked, is the lower anchor of the results
tables (``eval.py --policy known-map``, :class:`permqn.planners.reference.KnownMapPolicy`): no bumps,
and only the revisits the map's shape forces.

Solver (:func:`solve_tour`), ours, deterministic: the same map, base, ``effort`` and ``seed`` give the
same tour on every machine (an effort budget, never a wall-clock limit).

1. Distances: a breadth-first search from every coverable cell gives the ``n x n`` matrix (int16,
   so ``n`` is capped: :data:`MAX_CELLS`) and each cell's :data:`NEIGHBOURS` nearest cells in the
   search's order (the candidate lists of the local search).
2. Start: nearest unvisited cell first, ties to the one with the fewest unvisited coverable
   4-neighbours (Warnsdorff's rule: finish a corridor before leaving it), then the lower index.
3. Local search over the open path (the base fixed first, the end free: the edge after the last
   cell costs 0): 2-opt (reverse a stretch) and Or-opt (move a stretch of 1 to 3 cells elsewhere,
   either way round), both over the candidate lists, first improvement, a work queue of the cells
   whose edges changed.
4. Iterated local search: ``effort * n`` kicks, each a *double bridge* near a random position (two
   adjacent stretches of 1 to 50 cells swap places, a move 2-opt and Or-opt cannot undo in one
   step), then the local search again; the result is kept if the tour is no longer, else undone.
   Kicks come from a xorshift generator seeded by ``seed``.

The walk (:attr:`Tour.walk`) joins consecutive tour cells by shortest paths (neighbours searched in
action order: up, down, left, right) and skips a tour cell the walk has already crossed (never
longer, by the triangle inequality); its length is :attr:`Tour.steps`.

Measured on the shipped maps (``effort`` :data:`DEFAULT_EFFORT`, seed 0, base = the first free cell
in row-major order, steps_ratio = steps / (n_free - 1)), beside LKH-3's tour for the same problem and
the bound; solve time in CPU seconds on a 2-core x86 machine, numba's compilation excluded (about
20 s once, then cached on disk):

=================  ======  ===========  =====  =====  ========
map                n_free  steps_ratio  LKH-3  bound  CPU (s)
=================  ======  ===========  =====  =====  ========
empty-32-32          1024        1.000  1.004  1.000       0.2
random-32-32-10       922        1.030  1.038  1.005       0.2
random-32-32-20       819        1.081  1.089  1.022       0.1
empty-64-64          4096        1.000  1.000  1.000       1.1
random-64-64-20      3270        1.083  1.095  1.028       1.1
lak307d              4706        1.006  1.009  1.001       2.3
=================  ======  ===========  =====  =====  ========

(``effort`` 0, the local search alone: 1.148 on random-32-32-20, 1.144 on random-64-64-20; effort 60:
1.080 and 1.078 in three times the time.)

Above :data:`MAX_CELLS` coverable cells (Berlin_1_256 has 46,880) the distance matrix is too large
(``n^2`` int16: 200 MB at the cap, 4.4 GB for Berlin; a random 110x110 map of 9,627 cells takes 26 CPU
seconds); :func:`solve_tour` then returns no tour (``Tour.solved`` False, with the reason in
``Tour.message``) and the lower bound only (:func:`steps_lower_bound`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from permqn.world import kernels

if kernels.numba is not None:
    njit = kernels.njit
else:  # pragma: no cover - numba is a dependency; without it the solver runs as (slow) Python
    def njit(**options):
        return lambda fn: fn

#: Most coverable cells :func:`solve_tour` accepts: the distance matrix is ``n^2`` int16 (200 MB at the cap).
MAX_CELLS = 10000
#: Kicks of the iterated local search per coverable cell (the solver's effort budget).
DEFAULT_EFFORT = 20
#: Length of each cell's candidate list (its nearest cells by path length).
NEIGHBOURS = 10
#: Longest stretch a kick moves.
KICK_SPAN = 50

_DELTAS = ((-1, 0), (1, 0), (0, -1), (0, 1))  # action order: up, down, left, right


# ----------------------------------------------------------------------------------------------
# Cells, bound
# ----------------------------------------------------------------------------------------------


def _coverable(obstacle: np.ndarray, base: Sequence[int]) -> np.ndarray:
    """Bool ``[H, W]``: the 4-connected free component of ``base``."""
    from permqn.common.maps import coverable_mask

    return coverable_mask(np.asarray(obstacle, dtype=bool), (int(base[0]), int(base[1])))


def _degrees(cover: np.ndarray) -> np.ndarray:
    """Int ``[H, W]``: each cell's number of coverable 4-neighbours."""
    padded = np.pad(cover, 1).astype(np.int32)
    return padded[:-2, 1:-1] + padded[2:, 1:-1] + padded[1:-1, :-2] + padded[1:-1, 2:]


def steps_lower_bound(obstacle_grid: np.ndarray, base: Sequence[int]) -> int:
    """A lower bound on the steps of any walk from ``base`` that visits every coverable cell.

    ``n_free - 1`` moves reach the ``n_free - 1`` cells other than the base, one new cell a move at
    best. A *dead end* (a coverable cell with exactly one coverable 4-neighbour) can only be left
    back through that neighbour, so a walk that visits it passes its neighbour twice unless the dead
    end is where the walk starts or ends: every dead end beyond two forces one revisit.

    Args:
        obstacle_grid: bool ``[H, W]``, ``True`` on obstacles.
        base: the start cell ``(row, col)``, free.

    Returns:
        ``n_free - 1 + max(0, dead_ends - 2)``, with ``n_free`` the coverable cells (the base's
        4-connected free component) and ``dead_ends`` counted among them (a lone base cell: 0).
    """
    cover = _coverable(obstacle_grid, base)
    n_free = int(cover.sum())
    if n_free <= 1:
        return 0
    dead_ends = int(((_degrees(cover) == 1) & cover).sum())
    return n_free - 1 + max(0, dead_ends - 2)


# ----------------------------------------------------------------------------------------------
# Kernels (numba)
# ----------------------------------------------------------------------------------------------


@njit()
def _all_distances(free, height, width, cells, index, k):  # pragma: no cover - compiled
    """BFS from every cell: (int16 [n, n] distances, int32 [n, k] nearest cells in BFS order)."""
    n = cells.shape[0]
    dist = np.full((n, n), -1, dtype=np.int16)
    neigh = np.full((n, k), -1, dtype=np.int32)
    queue = np.empty(n, dtype=np.int32)
    seen = np.full(height * width, -1, dtype=np.int32)
    dr = (-1, 1, 0, 0)
    dc = (0, 0, -1, 1)
    for s in range(n):
        head, tail = 0, 1
        queue[0] = cells[s]
        seen[cells[s]] = s
        row = dist[s]
        row[s] = 0
        found = 0
        while head < tail:
            u = queue[head]
            head += 1
            du = row[index[u]]
            r, c = u // width, u % width
            for a in range(4):
                rr, cc = r + dr[a], c + dc[a]
                if rr < 0 or rr >= height or cc < 0 or cc >= width:
                    continue
                v = rr * width + cc
                if not free[v] or seen[v] == s:
                    continue
                seen[v] = s
                iv = index[v]
                row[iv] = du + 1
                if found < k:
                    neigh[s, found] = iv
                    found += 1
                queue[tail] = v
                tail += 1
    return dist, neigh


@njit()
def _greedy_order(dist, adj):  # pragma: no cover - compiled
    """Nearest unvisited first from node 0; ties: fewest unvisited 4-neighbours, then lowest index."""
    n = dist.shape[0]
    visited = np.zeros(n, dtype=np.bool_)
    deg = np.zeros(n, dtype=np.int32)
    for i in range(n):
        for a in range(4):
            if adj[i, a] >= 0:
                deg[i] += 1
    order = np.empty(n, dtype=np.int32)
    cur = 0
    for step in range(n):
        order[step] = cur
        visited[cur] = True
        for a in range(4):
            j = adj[cur, a]
            if j >= 0:
                deg[j] -= 1
        if step == n - 1:
            break
        best, bd, bg = -1, 1 << 30, 1 << 30
        row = dist[cur]
        for j in range(n):
            if visited[j]:
                continue
            d = row[j]
            if d < bd or (d == bd and deg[j] < bg):
                best, bd, bg = j, d, deg[j]
        cur = best
    return order


@njit(inline="always")
def _e(dist, t, n, i, j):  # pragma: no cover - compiled
    """Distance between the cells at path positions i and j (position n is the free end: 0)."""
    if i >= n or j >= n:
        return 0
    return np.int32(dist[t[i], t[j]])


@njit()
def _reverse(t, pos, i, j):  # pragma: no cover - compiled
    while i < j:
        a, b = t[i], t[j]
        t[i], t[j] = b, a
        pos[b], pos[a] = i, j
        i += 1
        j -= 1


@njit()
def _move_segment(t, pos, s, e, k, rev, buf):  # pragma: no cover - compiled
    """Move t[s..e] to after position k (k < s - 1 or k > e), reversed if ``rev``. Returns (lo, hi)."""
    length = e - s + 1
    for q in range(length):
        buf[q] = t[e - q] if rev else t[s + q]
    if k > e:
        for q in range(e + 1, k + 1):
            t[q - length] = t[q]
            pos[t[q - length]] = q - length
        for q in range(length):
            t[k - length + 1 + q] = buf[q]
            pos[buf[q]] = k - length + 1 + q
        return s, k
    for q in range(s - 1, k, -1):
        t[q + length] = t[q]
        pos[t[q + length]] = q + length
    for q in range(length):
        t[k + 1 + q] = buf[q]
        pos[buf[q]] = k + 1 + q
    return k + 1, e


@njit()
def _push(queue, inq, state, node):  # pragma: no cover - compiled
    if not inq[node]:
        inq[node] = True
        n = queue.shape[0]
        queue[state[1] % n] = node
        state[1] += 1


@njit()
def _push_pos(queue, inq, state, t, n, p):  # pragma: no cover - compiled
    if 0 <= p < n:
        _push(queue, inq, state, t[p])


@njit()
def _improve_node(dist, neigh, t, pos, n, a, buf, span):  # pragma: no cover - compiled
    """Apply the first improving 2-opt or Or-opt move found at node ``a``; return its (negative)
    change of length, or 0 when there is none. ``span`` receives the changed range of positions
    (``span[0]..span[1]``, one beyond each end) and the new ends of the moved stretch
    (``span[2]``, ``span[3]``)."""
    i = pos[a]
    k = neigh.shape[1]
    # --- 2-opt, successor side: edges (a, a+) and (c, c+) -> (a, c), (a+, c+)
    ga = _e(dist, t, n, i, i + 1)
    for q in range(k):
        c = neigh[a, q]
        if c < 0:
            break
        dac = np.int32(dist[a, c])
        if dac >= ga:
            break
        j = pos[c]
        delta = dac + _e(dist, t, n, i + 1, j + 1) - ga - _e(dist, t, n, j, j + 1)
        if delta < 0:
            lo, hi = (i + 1, j) if i < j else (j + 1, i)
            _reverse(t, pos, lo, hi)
            span[0], span[1], span[2], span[3] = lo - 1, hi + 1, lo, hi
            return delta
    # --- 2-opt, predecessor side: edges (a-, a) and (c-, c) -> (a, c), (a-, c-)
    if i >= 1:
        gp = _e(dist, t, n, i - 1, i)
        for q in range(k):
            c = neigh[a, q]
            if c < 0:
                break
            dac = np.int32(dist[a, c])
            if dac >= gp:
                break
            j = pos[c]
            if j < 1:
                continue
            delta = dac + _e(dist, t, n, i - 1, j - 1) - gp - _e(dist, t, n, j - 1, j)
            if delta < 0:
                lo, hi = (i, j - 1) if i < j else (j, i - 1)
                _reverse(t, pos, lo, hi)
                span[0], span[1], span[2], span[3] = lo - 1, hi + 1, lo, hi
                return delta
    # --- Or-opt: a stretch of 1..3 cells starting or ending at a, moved next to a's candidates
    for length in range(1, 4):
        for side in range(2):
            s = i if side == 0 else i - length + 1
            e = s + length - 1
            if s < 1 or e > n - 1 or (side == 1 and length == 1):
                continue
            g = _e(dist, t, n, s - 1, s) + _e(dist, t, n, e, e + 1) - _e(dist, t, n, s - 1, e + 1)
            if g <= 0:
                continue
            for end in range(2):
                x = t[s] if end == 0 else t[e]
                for q in range(k):
                    c = neigh[x, q]
                    if c < 0:
                        break
                    dxc = np.int32(dist[x, c])
                    if dxc >= g:
                        break
                    pc = pos[c]
                    if s <= pc <= e:
                        continue
                    for w in range(2):
                        kk = pc - 1 + w
                        if kk < 0 or (s - 1 <= kk <= e):
                            continue
                        old = _e(dist, t, n, kk, kk + 1)
                        # forward: u, t[s..e], v ; reversed: u, t[e..s], v
                        fwd = _e(dist, t, n, kk, s) + _e(dist, t, n, e, kk + 1)
                        bwd = _e(dist, t, n, kk, e) + _e(dist, t, n, s, kk + 1)
                        add = min(fwd, bwd) - old
                        delta = add - g
                        if delta < 0:
                            lo, hi = _move_segment(t, pos, s, e, kk, bwd < fwd, buf)
                            first = kk - length + 1 if kk > e else kk + 1
                            span[0], span[1], span[2], span[3] = lo - 1, hi + 1, first, first + length - 1
                            return delta
    return 0


@njit()
def _local_search(dist, neigh, t, pos, n, queue, inq, state, buf, touched):  # pragma: no cover
    """Run improving moves until the queue is empty; returns the total delta; widens ``touched``."""
    total = 0
    span = np.zeros(4, dtype=np.int64)
    while state[0] < state[1]:
        a = queue[state[0] % n]
        state[0] += 1
        inq[a] = False
        while True:
            delta = _improve_node(dist, neigh, t, pos, n, a, buf, span)
            if delta == 0:
                break
            total += delta
            lo, hi = max(span[0], 0), min(span[1], n - 1)
            touched[0] = min(touched[0], lo)
            touched[1] = max(touched[1], hi)
            # the cells at the ends of the changed edges go back on the queue
            for p in (lo, lo + 1, hi - 1, hi, span[2] - 1, span[2], span[3], span[3] + 1):
                _push_pos(queue, inq, state, t, n, p)
    return total


@njit()
def _cost(dist, t, n):  # pragma: no cover - compiled
    total = 0
    for i in range(n - 1):
        total += np.int32(dist[t[i], t[i + 1]])
    return total


@njit()
def _xorshift(state):  # pragma: no cover - compiled
    x = state[0]
    x ^= (x << np.uint64(13))
    x ^= (x >> np.uint64(7))
    x ^= (x << np.uint64(17))
    state[0] = x
    return x


@njit()
def _ils(dist, neigh, order, kicks, seed, kick_span):  # pragma: no cover - compiled
    """Iterated local search from ``order`` (node 0 first, fixed); returns (order, cost)."""
    n = order.shape[0]
    t = order.copy()
    pos = np.empty(n, dtype=np.int32)
    for i in range(n):
        pos[t[i]] = i
    queue = np.empty(n, dtype=np.int32)
    inq = np.zeros(n, dtype=np.bool_)
    state = np.zeros(2, dtype=np.int64)
    buf = np.empty(max(kick_span * 2, 4), dtype=np.int32)
    touched = np.zeros(2, dtype=np.int64)
    for i in range(n):
        _push(queue, inq, state, t[i])
    touched[0], touched[1] = n, -1
    _local_search(dist, neigh, t, pos, n, queue, inq, state, buf, touched)
    cost = _cost(dist, t, n)
    if n < 5:
        return t, cost
    best = t.copy()
    rng = np.empty(1, dtype=np.uint64)
    rng[0] = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(0x2545F4914F6CDD1D)
    if rng[0] == 0:
        rng[0] = np.uint64(1)
    big = np.empty(2 * kick_span + 2, dtype=np.int32)
    for _ in range(kicks):
        # double bridge: A B C D -> A C B D, B = t[p..p+l1-1], C = t[p+l1..p+l1+l2-1]
        l1 = 1 + np.int64(_xorshift(rng) % np.uint64(kick_span))
        l2 = 1 + np.int64(_xorshift(rng) % np.uint64(kick_span))
        if l1 + l2 > n - 1:
            l1 = 1
            l2 = 1
        p = 1 + np.int64(_xorshift(rng) % np.uint64(n - l1 - l2))
        e = p + l1 + l2 - 1
        delta = (_e(dist, t, n, p - 1, p + l1) + _e(dist, t, n, e, p) + _e(dist, t, n, p + l1 - 1, e + 1)
                 - _e(dist, t, n, p - 1, p) - _e(dist, t, n, p + l1 - 1, p + l1) - _e(dist, t, n, e, e + 1))
        for q in range(l2):
            big[q] = t[p + l1 + q]
        for q in range(l1):
            big[l2 + q] = t[p + q]
        for q in range(l1 + l2):
            t[p + q] = big[q]
            pos[big[q]] = p + q
        touched[0], touched[1] = p - 1, min(e + 1, n - 1)
        for q in (p - 1, p, p + l2 - 1, p + l2, e, e + 1):
            _push_pos(queue, inq, state, t, n, q)
        delta += _local_search(dist, neigh, t, pos, n, queue, inq, state, buf, touched)
        lo, hi = touched[0], touched[1]
        if delta <= 0:
            cost += delta
            for q in range(lo, hi + 1):
                best[q] = t[q]
        else:
            for q in range(lo, hi + 1):
                t[q] = best[q]
                pos[t[q]] = q
    return best, cost


@njit()
def _walk(free, height, width, cells, index, order):  # pragma: no cover - compiled
    """The walk along ``order`` (node indices): shortest paths between consecutive unvisited tour
    cells (BFS, neighbours in action order), tour cells already crossed skipped. Flat cells."""
    n = order.shape[0]
    size = height * width
    covered = np.zeros(n, dtype=np.bool_)
    parent = np.full(size, -1, dtype=np.int64)
    seen = np.full(size, -1, dtype=np.int64)
    queue = np.empty(size, dtype=np.int64)
    out = np.empty(max(4 * n, 1), dtype=np.int64)
    m = 0
    cur = cells[order[0]]
    out[m] = cur
    m += 1
    covered[order[0]] = True
    dr = (-1, 1, 0, 0)
    dc = (0, 0, -1, 1)
    path = np.empty(size, dtype=np.int64)
    for step in range(1, n):
        goal_node = order[step]
        if covered[goal_node]:
            continue
        goal = cells[goal_node]
        head, tail = 0, 1
        queue[0] = cur
        seen[cur] = step
        parent[cur] = -1
        while head < tail:
            u = queue[head]
            head += 1
            if u == goal:
                break
            r, c = u // width, u % width
            for a in range(4):
                rr, cc = r + dr[a], c + dc[a]
                if rr < 0 or rr >= height or cc < 0 or cc >= width:
                    continue
                v = rr * width + cc
                if not free[v] or seen[v] == step:
                    continue
                seen[v] = step
                parent[v] = u
                queue[tail] = v
                tail += 1
        length = 0
        v = goal
        while v != cur:
            path[length] = v
            length += 1
            v = parent[v]
        if m + length > out.shape[0]:
            bigger = np.empty(2 * (m + length), dtype=np.int64)
            bigger[:m] = out[:m]
            out = bigger
        for q in range(length - 1, -1, -1):
            out[m] = path[q]
            m += 1
            covered[index[path[q]]] = True
        cur = goal
    return out[:m]


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------


@dataclass
class Tour:
    """A covering walk of a known map (or, above :data:`MAX_CELLS`, only its lower bound).

    Attributes:
        solved: whether a tour was computed (False above the cell cap).
        n_free: coverable cells (the base's 4-connected free component).
        lower_bound: :func:`steps_lower_bound` of the map and base.
        steps: moves of :attr:`walk` (``None`` when not solved).
        order: the tour, ``(row, col)`` per coverable cell, the base first.
        walk: the cells the robot stands on, move by move, the base first (``len(walk) = steps + 1``).
        message: why there is no tour, when there is none.
    """

    solved: bool
    n_free: int
    lower_bound: int
    steps: Optional[int] = None
    order: list = field(default_factory=list)
    walk: list = field(default_factory=list)
    message: str = ""

    @property
    def steps_ratio(self) -> Optional[float]:
        """``steps / (n_free - 1)`` (1.0 is a walk without a revisit), ``None`` when not solved."""
        if self.steps is None:
            return None
        return self.steps / max(self.n_free - 1, 1)


def map_digest(obstacle: np.ndarray) -> str:
    """SHA-256 of a map's shape and obstacle bits (the key of cached tours)."""
    grid = np.ascontiguousarray(np.asarray(obstacle, dtype=bool))
    h = hashlib.sha256(f"{grid.shape[0]}x{grid.shape[1]}:".encode())
    h.update(np.packbits(grid).tobytes())
    return h.hexdigest()


_CACHE: dict = {}


def solve_tour(obstacle: np.ndarray, base: Sequence[int], effort: int = DEFAULT_EFFORT, seed: int = 0,
               max_cells: Optional[int] = None) -> Tour:
    """A near-shortest open walk from ``base`` over every coverable cell of a known map.

    Deterministic: the same arguments give the same tour (no wall-clock limit). Results are kept in
    memory per (map digest, base, effort, seed), so episodes of one map and base solve once.

    Args:
        obstacle: bool ``[H, W]``, ``True`` on obstacles (the true map).
        base: the start cell ``(row, col)``, free.
        effort: kicks of the iterated local search per coverable cell (0: the local search only).
        seed: seed of the kicks.
        max_cells: the most coverable cells solved (default :data:`MAX_CELLS`); above it no tour,
            only the bound.

    Returns:
        a :class:`Tour`.
    """
    obstacle = np.ascontiguousarray(np.asarray(obstacle, dtype=bool))
    base = (int(base[0]), int(base[1]))
    max_cells = MAX_CELLS if max_cells is None else int(max_cells)
    cover = _coverable(obstacle, base)
    n = int(cover.sum())
    if n > max_cells:
        bound = steps_lower_bound(obstacle, base)
        return Tour(False, n, bound, message=(
            f"{n} coverable cells is above the solver's cap of {max_cells} (an n x n distance matrix): "
            f"no tour, only the lower bound {bound} steps"))
    key = (map_digest(obstacle), base, int(effort), int(seed))
    if key in _CACHE:
        return _CACHE[key]
    bound = steps_lower_bound(obstacle, base)
    height, width = cover.shape
    flat = cover.reshape(-1)
    others = np.flatnonzero(flat)
    b = base[0] * width + base[1]
    cells = np.concatenate([[b], others[others != b]]).astype(np.int64)
    index = np.full(height * width, -1, dtype=np.int32)
    index[cells] = np.arange(n, dtype=np.int32)
    free = flat.astype(np.bool_)
    k = min(NEIGHBOURS, max(n - 1, 1))
    dist, neigh = _all_distances(free, height, width, cells, index, k)
    adj = np.full((n, 4), -1, dtype=np.int32)
    rows, cols = cells // width, cells % width
    for a, (dr, dc) in enumerate(_DELTAS):
        rr, cc = rows + dr, cols + dc
        ok = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
        nb = np.where(ok, rr.clip(0, height - 1) * width + cc.clip(0, width - 1), 0)
        adj[:, a] = np.where(ok, index[nb], -1)
    order = _greedy_order(dist, adj)
    order, _ = _ils(dist, neigh, order, int(effort) * n, int(seed), KICK_SPAN)
    walk = _walk(free, height, width, cells, index, order)
    tour = Tour(True, n, bound, steps=int(len(walk) - 1),
                order=[(int(c // width), int(c % width)) for c in cells[order]],
                walk=[(int(c // width), int(c % width)) for c in walk])
    _CACHE[key] = tour
    return tour
