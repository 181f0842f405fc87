"""Fused CPU kernels of the step: world, observation, reward terms, read-outs; and of the reset (numba).

The torch path of :meth:`permqn.world.core.World.step`,
:meth:`permqn.world.observation.ObservationBuilder.update` and ``observe``,
:func:`permqn.paper.rewards.reward_terms` and the env's read-outs is a fixed sequence of a few hundred
vectorized ops. On the CPU each op costs a few microseconds of dispatch before it touches a byte, so at one
robot (``eval.py`` on a big map) the step is all overhead, and at B = 1024 the ops' passes over
small ``[B]`` and ``[B, K]`` tensors still dominate. These kernels do the same work in one pass per
robot, compiled by numba: same state, same events, same bytes (``tests/test_fused.py`` steps both
paths side by side over random trajectories and compares every state tensor, event and
observation; the reward terms, computed here in float64, agree with torch's float32 to rounding).

:func:`team_step` runs :meth:`permqn.world.team.TeamWorld.step` with full communication the same
way (the occupancy rule, the marks around the world step, the union coverage and the merge of the
touched cells into every team mate's map).

They cover the paper's task and the ``return_to_base`` mission: no dock action and no dynamic
obstacles (those keep the torch path, as does every non-CPU device). ``PERMQN_FUSED=0`` in the
environment turns them off; without numba installed they are off.

The kernels take numpy views of the CPU tensors (``Tensor.numpy()`` shares memory) and write in
place, so the world's tensors stay the same objects.
"""

from __future__ import annotations

import operator
import os

import numpy as np
import torch

try:  # numba is a dependency; the torch path still runs without it
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED
from permqn.world.events import Events

#: Whether the fused kernels can run in this process (numba importable and not turned off).
AVAILABLE = numba is not None and os.environ.get("PERMQN_FUSED", "1") != "0"


def on(device) -> bool:
    """Whether tensors on ``device`` go through the fused kernels (numba present, on, a CPU device)."""
    return AVAILABLE and torch.device(device).type == "cpu"


def enabled_for(device, *, dock: bool, n_dynamic: int) -> bool:
    """Whether a world with these options on ``device`` steps through the fused kernels."""
    return on(device) and not dock and n_dynamic == 0


def set_enabled(env, enabled: bool) -> None:
    """Switch a :class:`permqn.envs.coverage.CoverageEnv`'s world step, observation, guide and reward terms
    between the fused kernels and the torch ops (benchmarks and tests compare the two); ``enabled``
    only takes where the kernels apply."""
    w = env.world
    w.fused = bool(enabled) and enabled_for(w.device, dock=w.rules.dock, n_dynamic=w.n_dynamic)
    env.views.fused = env.guide.fused = env.fused_reward = bool(enabled) and on(w.device)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.numpy()


def njit(**options):
    """``numba.njit`` with an on-disk cache where numba finds a writable place for one (else none).
    ``error_model="numpy"``: a division by zero gives inf/NaN as torch does, not an exception."""
    def wrap(fn):
        try:
            return numba.njit(cache=True, nogil=True, error_model="numpy", **options)(fn)
        except RuntimeError:  # no cache locator (read-only install): compile on each start
            return numba.njit(nogil=True, error_model="numpy", **options)(fn)
    return wrap


if numba is not None:
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic
    def _copy_bytes(typingctx, dst, dst_at, src, src_at, n):
        """``dst[dst_at: dst_at + n] = src[src_at: src_at + n]`` of flat uint8 arrays as one memcpy
        (an element loop over a crop row of ~11 bytes runs at a quarter of its speed)."""
        def codegen(context, builder, sig, args):
            d = context.make_array(sig.args[0])(context, builder, args[0])
            s_ = context.make_array(sig.args[2])(context, builder, args[2])
            cgutils.raw_memcpy(builder, builder.gep(d.data, [args[1]]), builder.gep(s_.data, [args[3]]), args[4], 1)
        return numba.types.void(dst, dst_at, src, src_at, n), codegen

    @intrinsic
    def _fill_bytes(typingctx, dst, dst_at, value, n):
        """``dst[dst_at: dst_at + n] = value`` of a flat uint8 array as one memset."""
        def codegen(context, builder, sig, args):
            d = context.make_array(sig.args[0])(context, builder, args[0])
            v = builder.trunc(args[2], cgutils.int8_t)
            cgutils.memset(builder, builder.gep(d.data, [args[1]]), args[3], v)
        return numba.types.void(dst, dst_at, value, n), codegen

    @intrinsic
    def _load8(typingctx, arr, at):
        """The 8 bytes ``arr[at: at + 8]`` of a flat uint8 array as one unaligned uint64 load."""
        def codegen(context, builder, sig, args):
            a = context.make_array(sig.args[0])(context, builder, args[0])
            i64 = cgutils.ir.IntType(64)
            return builder.load(builder.bitcast(builder.gep(a.data, [args[1]]), i64.as_pointer()), align=1)
        return numba.types.uint64(arr, at), codegen

    @intrinsic
    def _store8(typingctx, arr, at, value):
        """``arr[at: at + 8] = value``'s 8 bytes (a flat uint8 array, one unaligned uint64 store)."""
        def codegen(context, builder, sig, args):
            a = context.make_array(sig.args[0])(context, builder, args[0])
            i64 = cgutils.ir.IntType(64)
            builder.store(args[2], builder.bitcast(builder.gep(a.data, [args[1]]), i64.as_pointer()), align=1)
        return numba.types.void(arr, at, value), codegen

    _jit = njit()
    _LANES = np.uint64(0x0101010101010101)  # one in every byte of a word

    @_jit
    def _world_step(action, pos, moves, obstacle, known, visited, codes, cost_map, varying, energy, budget,
                    heading, steps, path, bumps, revisits, n_visited, n_free, t90, t99, th90, th99, R,
                    moved, bump, new_cell, revisit, cost_out, p_prev, touched, touched_old, touched_first, lo, hi):
        """The world step of the rows ``lo .. hi - 1`` (:func:`world_step`: all of them)."""
        B, H, W = obstacle.shape
        for b in range(lo, hi):
            p_prev[b] = energy[b] / budget[b]
            a = action[b]
            if a < 0 or a >= moves.shape[0]:
                raise ValueError("action out of range (0-3: up, down, left, right)")
            r0, c0 = pos[b, 0], pos[b, 1]
            tr, tc = r0 + moves[a, 0], c0 + moves[a, 1]
            in_map = 0 <= tr < H and 0 <= tc < W
            tr = min(max(tr, 0), H - 1)
            tc = min(max(tc, 0), W - 1)
            blocked = (not in_map) or obstacle[b, tr, tc]
            mv = not blocked
            kt, vt = known[b, tr, tc], visited[b, tr, tc]
            touched[b, 0] = tr * W + tc
            touched_old[b, 0] = VISITED if vt else kt
            nc = mv and not vt
            moved[b], bump[b], new_cell[b], revisit[b] = mv, blocked, nc, mv and vt
            if blocked and in_map and not vt:
                kt = OBSTACLE
            elif nc:
                kt = FREE
            known[b, tr, tc] = kt
            vn = vt or mv
            visited[b, tr, tc] = vn
            codes[b, tr, tc] = VISITED if vn else kt
            if mv:
                pos[b, 0], pos[b, 1] = tr, tc
            heading[b] = a
            c = cost_map[b, tr, tc] if (varying and mv) else np.float32(1.0)
            cost_out[b] = c
            e = energy[b] - c
            energy[b] = e if e > 0 else np.float32(0.0)
            steps[b] += 1
            path[b] += mv
            bumps[b] += blocked
            revisits[b] += mv and vt
            n_visited[b] += nc
            # sensing ahead along the heading, stopping at the first obstacle
            dr, dc = moves[a, 0], moves[a, 1]
            r, cc = pos[b, 0], pos[b, 1]
            alive = True
            for k in range(1, R + 1):
                sr, sc = r + k * dr, cc + k * dc
                alive = alive and (0 <= sr < H and 0 <= sc < W)
                sr = min(max(sr, 0), H - 1)
                sc = min(max(sc, 0), W - 1)
                blk = obstacle[b, sr, sc]
                old = known[b, sr, sc]
                vis = visited[b, sr, sc]
                old_code = VISITED if vis else old
                touched[b, k] = sr * W + sc
                touched_old[b, k] = old_code
                if alive and not vis:
                    code = OBSTACLE if blk else FREE
                    known[b, sr, sc] = code
                    codes[b, sr, sc] = code
                alive = alive and not blk
            nf = np.float32(max(n_free[b], 1))
            cov = np.float32(n_visited[b]) / nf
            if t90[b] < 0 and cov >= th90:
                t90[b] = steps[b]
            if t99[b] < 0 and cov >= th99:
                t99[b] = steps[b]
            for j in range(R + 1):
                first = True
                for i in range(j):
                    if touched[b, i] == touched[b, j]:
                        first = False
                touched_first[b, j] = first

    @_jit
    def _obs_update(cells, old, first, codes_flat, HW, cell_lut, delta_lut, chan3, counts, Rc, lut, lut_max,
                    lut_off, src, R, kpad, Pk, k25, p5):
        n, K = cells.shape
        S = lut_max.shape[0]
        for b in range(n):
            # block counts of every pooled scale: all adds of this robot, then the renders
            for k in range(K):
                cell = cells[b, k]
                new = codes_flat[b * HW + cell]
                if S and first[b, k]:
                    row = old[b, k] * 4 + new
                    for ch in range(3):
                        d = delta_lut[row, ch]
                        if d != 0:
                            for si in range(S):
                                counts[b * Rc + cell_lut[cell, si] + chan3[ch, si]] += d
            # A block's byte changes only with its count, i.e. where a touched cell's code changed (a
            # revisit or a re-sensed cell renders nothing; the buffer's bytes stay lut[count]).
            for k in range(K):
                cell = cells[b, k]
                if codes_flat[b * HW + cell] == old[b, k]:
                    continue
                for ch in range(3):
                    for si in range(S):
                        at = cell_lut[cell, si] + chan3[ch, si]
                        cnt = counts[b * Rc + at]
                        cnt = min(max(cnt, 0), lut_max[si])
                        src[b * R + at] = lut[cnt + lut_off[si]]
            # full resolution: the touched cells' codes, then each one's 5 pixels (itself, 4 neighbours)
            for k in range(K):
                cell = cells[b, k]
                kpad[b * Pk + cell_lut[cell, S]] = codes_flat[b * HW + cell]
            for k in range(K):
                cell = cells[b, k]
                kat = b * Pk + cell_lut[cell, S]
                px = b * R + cell_lut[cell, S + 1]
                for j in range(5):
                    base = kat + k25[j * 5]
                    unk = False
                    for i in range(1, 5):
                        if kpad[kat + k25[j * 5 + i]] == UNKNOWN:
                            unk = True
                    src[px + p5[j]] = kpad[base] + (4 if unk else 0)



    @njit(inline="always")
    def _find(parent, i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    @_jit
    def _label_cover(obstacle, H, W, start, cover, n_free):
        """Per map (rows of the flat ``obstacle`` ``[n, H * W]``): the 4-connected free component
        holding ``start`` (flat; -1 = the largest, the first in row-major order on a tie), written to
        ``cover``, and its size to ``n_free``.

        Union-find over the runs of free cells of each row (a random 128 x 128 map at density 0.2 has
        ~2,600 runs for ~13,000 free cells): a row's runs are found without a branch per cell (from
        the positions where a cell differs from the one before it) and each is joined to the runs it
        overlaps in the row above; a union keeps the smaller index. Runs are numbered in row-major
        order, so a component's root is its first run, and taking the roots in index order orders the
        components as ``scipy.ndimage.label`` numbers them."""
        n, HW = obstacle.shape
        cap = HW // 2 + H + 1
        rs = np.empty(cap, dtype=np.int32)  # run starts (column)
        re = np.empty(cap, dtype=np.int32)  # run ends (column, exclusive)
        row0 = np.empty(H + 1, dtype=np.int32)  # index of each row's first run
        parent = np.empty(cap, dtype=np.int32)
        size = np.zeros(cap, dtype=np.int64)
        trans = np.empty(W + 2, dtype=np.int32)
        for m in range(n):
            ob = obstacle[m]
            nr = 0
            for r in range(H):
                row0[r] = nr
                at = r * W
                k = 0
                prev = True  # off the row counts as obstacle: transitions alternate start, end, ...
                for c in range(W):
                    cur = ob[at + c]
                    trans[k] = c
                    k += cur != prev
                    prev = cur
                if not prev:
                    trans[k] = W
                    k += 1
                for q in range(0, k, 2):
                    rs[nr] = trans[q]
                    re[nr] = trans[q + 1]
                    parent[nr] = nr
                    nr += 1
                if r > 0:  # join the overlapping runs of the row above (both lists sorted by column)
                    i, i1, j, j1 = row0[r - 1], row0[r], row0[r], nr
                    while i < i1 and j < j1:
                        if rs[i] < re[j] and rs[j] < re[i]:
                            a = _find(parent, i)
                            b = _find(parent, j)
                            if a < b:
                                parent[b] = a
                            elif b < a:
                                parent[a] = b
                        if re[i] < re[j]:
                            i += 1
                        else:
                            j += 1
            row0[H] = nr
            total = 0
            for l in range(nr):  # roots have smaller indices than their members: one pass resolves all
                parent[l] = parent[parent[l]]
                size[parent[l]] += re[l] - rs[l]
                total += re[l] - rs[l]
            best, best_size = -1, 0
            if start[m] >= 0:
                r, c = start[m] // W, start[m] % W
                for l in range(row0[r], row0[r + 1]):  # (a start on an obstacle covers nothing)
                    if rs[l] <= c < re[l]:
                        best = parent[l]
                        best_size = size[best]
            else:
                for l in range(nr):  # roots in index order: only a strictly larger size wins
                    if parent[l] == l and size[l] > best_size:
                        best, best_size = l, size[l]
            cv = cover[m].view(np.uint8)
            if 2 * best_size > total:  # most free cells: start from "free" and clear the other runs
                for q in range(HW):
                    cv[q] = not ob[q]
                for r in range(H):
                    for l in range(row0[r], row0[r + 1]):
                        if parent[l] != best:
                            _fill_bytes(cv, r * W + rs[l], 0, re[l] - rs[l])
            else:
                _fill_bytes(cv, 0, 0, HW)
                for r in range(H):
                    for l in range(row0[r], row0[r + 1]):
                        if best >= 0 and parent[l] == best:
                            _fill_bytes(cv, r * W + rs[l], 1, re[l] - rs[l])
            for l in range(nr):
                size[l] = 0
            n_free[m] = best_size

    @_jit
    def _kth_cells(cover, ks, out):
        """Per map (rows of the flat ``cover``) the flat index of its ``ks[m]``-th True cell: whole
        8-cell words are skipped by their count of True bytes."""
        n, HW = cover.shape
        for m in range(n):
            k = ks[m]
            cv = cover[m].view(np.uint8)
            i = 0
            while i + 8 <= HW:
                cnt = np.int64((_load8(cv, i) * _LANES) >> np.uint64(56))  # bytes of 0 / 1: their sum, in the top byte
                if k < cnt:
                    break
                k -= cnt
                i += 8
            while i < HW:
                if cv[i]:
                    if k == 0:
                        out[m] = i
                        break
                    k -= 1
                i += 1


    @_jit
    def nearest_one(kb, vb, r0, c0, sid, stamp, bits, layer, nxt, in_next, moves_row):
        """One robot's search of :func:`nearest_moves_np` (``kb`` / ``vb`` ``[H, W]``) with the caller's
        scratch arrays (``HW`` long; ``stamp`` and ``in_next`` hold no value equal to ``sid`` > 0, so
        they need no clearing between searches): writes the first-move mask into ``moves_row`` and
        returns the distance to the nearest target (0: none reachable)."""
        H, W = kb.shape
        stamp[r0 * W + c0] = sid
        n = 0
        for a in range(4):
            rr = r0 + (-1 if a == 0 else (1 if a == 1 else 0))
            cc = c0 + (-1 if a == 2 else (1 if a == 3 else 0))
            if 0 <= rr < H and 0 <= cc < W and kb[rr, cc] != OBSTACLE:
                q = rr * W + cc
                stamp[q] = sid
                bits[q] = 1 << a
                layer[n] = q
                n += 1
        dist, mask = 1, 0
        while n > 0:
            for t in range(n):
                q = layer[t]
                k = kb[q // W, q % W]
                if k == UNKNOWN or (k == FREE and not vb[q // W, q % W]):
                    mask |= bits[q]
            if mask:
                break
            m = 0
            for t in range(n):
                q = layer[t]
                r, c = q // W, q % W
                for j in range(4):
                    if j == 0:
                        if r == 0:
                            continue
                        nb = q - W
                    elif j == 1:
                        if r == H - 1:
                            continue
                        nb = q + W
                    elif j == 2:
                        if c == 0:
                            continue
                        nb = q - 1
                    else:
                        if c == W - 1:
                            continue
                        nb = q + 1
                    if in_next[nb] == sid:
                        bits[nb] |= bits[q]
                    elif stamp[nb] != sid and kb[nb // W, nb % W] != OBSTACLE:
                        stamp[nb] = sid
                        in_next[nb] = sid
                        bits[nb] = bits[q]
                        nxt[m] = nb
                        m += 1
            for t in range(m):  # the new layer; its cells leave the "being built" set
                layer[t] = nxt[t]
                in_next[nxt[t]] = 0
            n = m
            dist += 1
        for a in range(4):
            moves_row[a] = (mask >> a) & 1
        return dist if mask else 0


    @_jit
    def simulate_move(obstacle, known, visited, r, c, a, sensor_range, moves):
        """One move ``a`` of a simulated robot at ``(r, c)`` by the env's rules (the simulators of
        :mod:`permqn.learners.rollout` and :mod:`permqn.learners.window`): into a true obstacle
        (``obstacle`` ``[H, W]``) or off the map it bumps (and marks a known obstacle), else it moves,
        visits and marks the cell free; then the forward sensor marks up to ``sensor_range`` cells
        ahead, stopping at the first obstacle. Updates ``known`` / ``visited`` in place and returns
        ``(r, c, 1 if a cell was visited for the first time else 0)``."""
        H, W = obstacle.shape
        tr, tc = r + moves[a, 0], c + moves[a, 1]
        gained = 0
        if not (0 <= tr < H and 0 <= tc < W) or obstacle[tr, tc]:
            if 0 <= tr < H and 0 <= tc < W:
                known[tr, tc] = OBSTACLE
        else:
            r, c = tr, tc
            if not visited[r, c]:
                visited[r, c] = True
                gained = 1
            known[r, c] = FREE
        for k in range(1, sensor_range + 1):
            sr, sc = r + k * moves[a, 0], c + k * moves[a, 1]
            if not (0 <= sr < H and 0 <= sc < W):
                break
            if not visited[sr, sc]:
                known[sr, sc] = OBSTACLE if obstacle[sr, sc] else FREE
            if obstacle[sr, sc]:
                break
        return r, c, gained


    @_jit
    def bfs_scratch(HW):
        """The scratch arrays of :func:`nearest_one` for a map of ``HW`` cells: ``stamp`` (== search
        id: reached in this search), ``bits`` (first-move masks), ``layer`` and ``nxt`` (the frontier
        layers), ``in_next`` (== search id: in the layer being built)."""
        return (np.zeros(HW, dtype=np.int32), np.zeros(HW, dtype=np.uint8), np.empty(HW, dtype=np.int32),
                np.empty(HW, dtype=np.int32), np.zeros(HW, dtype=np.int32))

    @_jit
    def nearest_moves_np(known, visited, pos, moves_out, dist_out):
        """Per robot, a breadth-first search over the known map (``known`` int8 and ``visited``
        bool ``[B, H, W]``) to the nearest target, layer by layer, each reached cell carrying the bit
        mask of the first moves of the shortest paths reaching it (:func:`permqn.world.search.first_moves`)."""
        B, H, W = known.shape
        stamp, bits, layer, nxt, in_next = bfs_scratch(H * W)
        for b in range(B):
            dist_out[b] = nearest_one(known[b], visited[b], pos[b, 0], pos[b, 1], b + 1, stamp, bits, layer, nxt,
                                       in_next, moves_out[b])


    @njit(inline="always")
    def _byte(fraction):
        """``ObservationBuilder``'s ``_to_byte`` of one fraction in [0, 1]: rounded to float32 (torch's
        float32 quotient: one rounding of the exact one), times 255 in float32, rounded half to even."""
        return np.int64(np.rint(np.float64(np.float32(np.float64(np.float32(fraction)) * 255.0))))

    @njit(inline="always")
    def _expand_key8(x):
        """The ``s1`` planes (free, obstacle, visited, frontier: 255 or 0 per byte) of 8 key bytes at
        once. A key is ``code + 4 * frontier`` with the cell codes UNKNOWN 0, FREE 1, OBSTACLE 2,
        VISITED 3, so free = bit 0 (FREE or VISITED), obstacle = bit 1 without bit 0, visited = bits 0
        and 1, frontier = bit 2 and bit 0; ``tests/test_fused.py`` checks this against the
        observation's key tables."""
        b0 = x & _LANES
        b1 = (x >> np.uint64(1)) & _LANES
        b2 = (x >> np.uint64(2)) & _LANES
        ff = np.uint64(255)
        return b0 * ff, (b1 & ~b0) * ff, (b0 & b1) * ff, (b0 & b2) * ff

    @_jit
    def _observe(src, R, pos, base, W, pos_lut, nc, energy, budget, steps, max_steps, home, n_groups, group,
                 const_roff, kind, c1, key_channels, ov_a, ov_b, ov_h, chan_px, guide_ch, guide_px, moves, out):
        """The whole observation of every robot in one pass, as ``ObservationBuilder._observe_batched``
        builds it: each channel's rows copied from the rendered buffer (row start ``T[group[c]] +
        const_roff[c, i]``), channels of ``kind`` 1 zero-filled and of ``kind`` 2 skipped (the ``s1``
        expansion writes them), the ``s1`` key expanded, then the overlay and guide pixels."""
        B, C, L, _ = out.shape
        LL = L * L
        flat = out.reshape(-1)
        O = ov_a.shape[0]
        S = nc - 1
        T = np.empty(n_groups, dtype=np.int64)
        n_words = (LL + 7) // 8
        words = np.empty(n_words, dtype=np.uint64)
        for b in range(B):
            rb = b * R
            ob = b * C * LL
            at = pos[b, 0] * W + pos[b, 1]
            # the row start of every source group (see ObservationBuilder: zero row, battery, step
            # fraction, s1, global, centred scales, then the home plane)
            T[0] = 0
            T[1] = _byte(min(max(np.float64(energy[b]) / np.float64(budget[b]), 0.0), 1.0)) * L
            T[2] = _byte(min(max(np.float64(np.float32(steps[b])) / np.float64(np.float32(max(max_steps[b], 1))),
                                 0.0), 1.0)) * L
            T[3] = rb + pos_lut[at, 0]
            T[4] = rb
            for k in range(S):
                T[5 + k] = rb + pos_lut[at, 1 + k]
            if n_groups > 5 + S:
                T[5 + S] = _byte(home[b]) * L
            for c in range(C):
                kd = kind[c]
                if kd == 1:
                    _fill_bytes(flat, ob + c * LL, 0, LL)
                elif kd == 0:
                    t = T[group[c]]
                    if 8 <= L <= 16:  # a crop row as two overlapping 8-byte moves (memcpy's own trick, inline)
                        for i in range(L):
                            s0, d0 = t + const_roff[c, i], ob + c * LL + i * L
                            head, tail = _load8(src, s0), _load8(src, s0 + L - 8)
                            _store8(flat, d0, head)
                            _store8(flat, d0 + L - 8, tail)
                    else:
                        for i in range(L):
                            _copy_bytes(flat, ob + c * LL + i * L, src, t + const_roff[c, i], L)
            if c1 >= 0:  # 8 pixels at a time (_expand_key8); the key plane is read whole before it is overwritten
                k0 = ob + c1 * LL
                d0, d1, d2 = ob + key_channels[0] * LL, ob + key_channels[1] * LL, ob + key_channels[2] * LL
                for q in range(n_words):
                    words[q] = _load8(flat, k0 + min(8 * q, LL - 8))
                for q in range(n_words):
                    at8 = min(8 * q, LL - 8)
                    free, obstacle, visited, frontier = _expand_key8(words[q])
                    _store8(flat, d0 + at8, obstacle)
                    _store8(flat, d1 + at8, visited)
                    _store8(flat, d2 + at8, frontier)
                    _store8(flat, k0 + at8, free)
            if O:
                bt = base[b, 0] * W + base[b, 1]
                for k in range(O):
                    i = ov_a[k] * pos_lut[bt, nc + 2 * k] + ov_b[k] * pos_lut[at, nc + 2 * k] + ov_h[k]
                    j = ov_a[k] * pos_lut[bt, nc + 2 * k + 1] + ov_b[k] * pos_lut[at, nc + 2 * k + 1] + ov_h[k]
                    ok = 0 <= i < L and 0 <= j < L
                    i = min(max(i, 0), L - 1)
                    j = min(max(j, 0), L - 1)
                    flat[ob + chan_px[k] * LL + i * L + j] = 255 if ok else 0
            if guide_ch >= 0:
                for a in range(4):
                    flat[ob + guide_ch * LL + guide_px[a]] = 255 if moves[b, a] else 0

    @_jit
    def _reward_terms(new_cell, revisit, bump, steps, path, p, p_prev, full, at_base, empty, gd_prev, gd, c,
                      periodic, cumulative, delta, energy_aware, shaping, out):
        """:func:`permqn.paper.rewards.reward_terms` without mission terms, one pass per robot in float64
        (the torch function computes in float32, so the two agree to float32 rounding). ``c`` holds
        the config's constants rounded to float32 first, as torch rounds them: decay, period, path
        sign, path K, a1, b1, c2, energy k, n, k1, k2, gamma, epsilon, eta1-3, the three constant
        weights, the penalties, bonuses and the guide-shaping scale. ``out`` rows: the
        ``REWARD_PART_KEYS`` order (r_coverage, r_energy, r_path, r_penalty, r_terminal, r_shaping,
        w1, w2, w3), then the reward."""
        decay, period, path_sign, path_k, a1, b1, c2, ek, n = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
        B = p.shape[0]
        for b in range(B):
            st = float(steps[b])
            # Eq 2 (literal: sin(pi s) with exact reduction is 0 at integers; periodic: sin(2 pi s / T))
            x = 2.0 * st / period if periodic else st
            r = x - 2.0 * np.rint(x / 2.0)
            if r > 0.5:
                r = 1.0 - r
            elif r < -0.5:
                r = -1.0 - r
            sn = np.sin(np.pi * r)
            mod = 1.0 + 0.5 * sn if periodic else 1.0 + sn / period
            rc = decay ** st * mod if new_cell[b] else 0.0
            # Eqs 4-6, or their change
            pb = float(p[b])
            re = 0.0
            for k in range(2 if delta else 1):
                q = pb if k == 0 else float(p_prev[b])
                base = np.exp(-3.0 * (1.0 - q))
                if q >= n:
                    e = base + (a1 * q + b1) * q * q
                else:
                    e = base - c2 / (1.0 + np.exp(-ek * (q - n))) * (1.0 - q) ** 3
                re = re + e if k == 0 else re - e
            # Eq 3
            length = float(path[b]) if cumulative else (1.0 if (new_cell[b] or revisit[b]) else 0.0)
            rp = length * (1.0 + st / (path_k + st))
            # Eqs 8-10, or the constant weights
            if energy_aware:
                w1 = 1.0 / (1.0 + np.exp(-c[9] * (pb - n)) + c[13])
                w2 = c[10] / (1.0 + np.exp(-pb) + c[14])
                w3 = c[11] / (pb + c[12] + c[15])
            else:
                w1, w2, w3 = c[16], c[17], c[18]
            pen = -(c[19] if revisit[b] else 0.0) - (c[20] if bump[b] else 0.0)
            term = ((c[21] if full[b] else 0.0) + (c[22] if (full[b] and at_base[b]) else 0.0)
                    - (c[23] if empty[b] else 0.0))
            sh = c[24] * (float(gd_prev[b]) - float(gd[b])) if shaping else 0.0
            out[0, b], out[1, b], out[2, b], out[3, b], out[4, b] = rc, re, rp, pen, term
            out[5, b], out[6, b], out[7, b], out[8, b] = sh, w1, w2, w3
            # Eq 7 plus the extra terms, from the float32-rounded parts as torch sums them
            rp32 = np.float64(np.float32(path_sign * np.float64(out[2, b])))
            tot = (np.float64(out[6, b]) * np.float64(out[0, b]) + np.float64(out[7, b]) * np.float64(out[1, b])
                   + np.float64(out[8, b]) * rp32)
            out[9, b] = tot + np.float64(out[3, b]) + np.float64(out[4, b]) + np.float64(out[5, b])

    @_jit
    def _readouts(pos, base, codes, moves, packed, energy, budget, steps, path, bumps, revisits, n_visited, n_free,
                  t90, t99, free_unvisited, ints, floats, where):
        """Per robot, what the env glue reports besides the observation: which 4-neighbours are
        known free and unvisited; ``ints`` rows: the tabular state (the cell, or with ``packed`` the
        cell * 16 + the bits of its closed neighbours) then the counters of ``stats``; ``floats``
        rows: battery fraction, energy, coverage, energy used (float32 as torch computes them: one
        rounding of an exact quotient or difference); ``where`` ``[2, B, 2]``: position and base.
        The counters are copied in the order of :data:`READOUT_STATS`."""
        B, H, W = codes.shape
        for b in range(B):
            r, c = pos[b, 0], pos[b, 1]
            bits = 0
            for a in range(4):
                rr, cc = r + moves[a, 0], c + moves[a, 1]
                inside = 0 <= rr < H and 0 <= cc < W
                code = codes[b, min(max(rr, 0), H - 1), min(max(cc, 0), W - 1)]
                free_unvisited[b, a] = inside and code == FREE
                if (not inside) or code >= OBSTACLE:  # an obstacle or visited (OBSTACLE = 2, VISITED = 3)
                    bits |= 1 << a
            cell = r * W + c
            ints[0, b] = cell * 16 + bits if packed else cell
            ints[1, b], ints[2, b], ints[3, b], ints[4, b] = steps[b], path[b], bumps[b], revisits[b]
            ints[5, b], ints[6, b], ints[7, b], ints[8, b] = n_visited[b], n_free[b], t90[b], t99[b]
            p = np.float32(min(max(np.float64(energy[b]) / np.float64(budget[b]), 0.0), 1.0))
            floats[0, b] = p
            floats[1, b] = energy[b]
            floats[2, b] = np.float64(np.float32(n_visited[b])) / np.float64(np.float32(max(n_free[b], 1)))
            floats[3, b] = np.float64(1.0) - np.float64(p)
            where[0, b, 0], where[0, b, 1] = r, c
            where[1, b, 0], where[1, b, 1] = base[b, 0], base[b, 1]

    @_jit
    def _outcome(n_visited, n_free, pos, base, energy, steps, max_steps, out):
        """Rows of ``out`` [5, B]: full, at_base, empty, terminated, truncated (no mission)."""
        for b in range(n_visited.shape[0]):
            full = n_visited[b] >= n_free[b]
            empty = energy[b] <= 0
            term = full or empty
            out[0, b] = full
            out[1, b] = pos[b, 0] == base[b, 0] and pos[b, 1] == base[b, 1]
            out[2, b] = empty
            out[3, b] = term
            out[4, b] = steps[b] >= max_steps[b] and not term

    @_jit
    def _stagnation_update(keys, since_new, pointer, new_cell, key, window, repeat_limit, out):
        B, Wn = keys.shape
        for b in range(B):
            since_new[b] = 0 if new_cell[b] else since_new[b] + 1
            keys[b, pointer] = key[b]
            best = 0
            for i in range(Wn):
                ki = keys[b, i]
                if ki < 0:
                    continue
                cnt = 0
                for j in range(Wn):
                    if keys[b, j] == ki:
                        cnt += 1
                if cnt > best:
                    best = cnt
            out[b] = since_new[b] >= window or best > repeat_limit

    @njit(inline="always")
    def _resolve_team(pos, target, wants, cur, blocked):
        """One team's occupancy rule (``[K, 2]`` cells and targets, ``[K]`` wanted moves): robots in
        index order; a wanted move into a cell another robot holds at that moment is blocked."""
        K = wants.shape[0]
        for k in range(K):
            cur[k, 0], cur[k, 1] = pos[k, 0], pos[k, 1]
        for k in range(K):
            blocked[k] = False
            if not wants[k]:
                continue
            tr, tc = target[k, 0], target[k, 1]
            hit = False
            for j in range(K):
                if j != k and cur[j, 0] == tr and cur[j, 1] == tc:
                    hit = True
                    break
            if hit:
                blocked[k] = True
            else:
                cur[k, 0], cur[k, 1] = tr, tc

    @_jit
    def _team_resolve(pos, target, wants, cur, blocked):
        """:meth:`permqn.world.team.TeamWorld` occupancy rule of every team (``_resolve_team``)."""
        for b in range(wants.shape[0]):
            _resolve_team(pos[b], target[b], wants[b], cur[b], blocked[b])

    @njit(inline="always")
    def _is_mark(cell, k, own, cur, occ, W, R):
        """Whether ``cell`` stops robot ``k``'s move and ray as another robot does (and is never
        recorded): a mate's cell after the step within sensor range (``occ``: robot index + 1 at
        each robot's cell, 0 elsewhere), or (``own``) its own target."""
        if cell == own:
            return True
        j = occ[cell] - 1
        if j < 0 or j == k:
            return False
        return max(abs(cur[k, 0] - cur[j, 0]), abs(cur[k, 1] - cur[j, 1])) <= R

    @_jit
    def _team_step(action, out, K, pos, moves, obstacle, cost_map, varying, energy, budget, heading, steps, path,
                   bumps, revisits, n_visited, n_free, t90, t99, th90, th99, R, max_steps, base, team_known,
                   team_visited, team_codes, first_visitor, shared, shared_n, team_n, team_steps, robot_blocks, makespan,
                   with_outcome, moved, bump, new_cell, revisit, cost_out, p_prev, touched, touched_old,
                   touched_first, robot_blocked, team_new, row_out, team_out, scratch):
        """:meth:`permqn.world.team.TeamWorld.step` with full communication on the team's one known
        map (``team_known`` / ``team_visited`` / ``team_codes``, ``[B, H, W]``): per team the
        occupancy rule (``_resolve_team``), then every robot's world step as ``_world_step`` makes
        it on a map where the other robots' cells (and, for a blocked or out robot, its target) are
        obstacles that are never recorded -- first every robot's reads and writes against the map
        before the step, then the writes (a robot's writes in its own order; robots never disagree
        on a cell: a robot's cell is a mark to the others, and sensing agrees with the true map),
        so each robot sees the team's map as it was before the step, as the torch operations'
        per-robot maps do; then the frozen counters of the robots out, the union coverage, the team
        counts and (``with_outcome``) the outcome."""
        n_rows, H, W = obstacle.shape
        B = n_rows // K
        T = R + 1
        HW = H * W
        of = obstacle.reshape(n_rows, HW)
        tk, tv, tc = team_known.reshape(B, HW), team_visited.reshape(B, HW), team_codes.reshape(B, HW)
        fv, sh = first_visitor.reshape(B, HW), shared.reshape(B, HW)
        act, blk, occ = scratch  # occ: all 0 between steps
        tpos = np.empty((K, 2), dtype=np.int64)
        tcl = np.empty((K, 2), dtype=np.int64)
        wants = np.empty(K, dtype=np.bool_)
        cur = np.empty((K, 2), dtype=np.int64)
        # each robot's pending writes (cell, known, visited, code), in its order; at a mark: dropped
        w_cell = np.empty((K, T), dtype=np.int64)
        w_known = np.empty((K, T), dtype=np.int8)
        w_vis = np.empty((K, T), dtype=np.bool_)
        w_drop = np.empty((K, T), dtype=np.bool_)
        n_w = np.empty(K, dtype=np.int64)
        for b in range(B):
            r0 = b * K
            for k in range(K):  # targets and wanted moves (an out robot's action is 0, never wanted)
                i = r0 + k
                a = 0 if out[b, k] else action[i]
                if a < 0 or a >= moves.shape[0]:
                    raise ValueError("action out of range (0-3: up, down, left, right)")
                act[i] = a
                tpos[k, 0], tpos[k, 1] = pos[i, 0], pos[i, 1]
                tr, tc_ = pos[i, 0] + moves[a, 0], pos[i, 1] + moves[a, 1]
                in_map = 0 <= tr < H and 0 <= tc_ < W
                tcl[k, 0], tcl[k, 1] = min(max(tr, 0), H - 1), min(max(tc_, 0), W - 1)
                wants[k] = in_map and not obstacle[i, tcl[k, 0], tcl[k, 1]] and not out[b, k]
            _resolve_team(tpos, tcl, wants, cur, blk[b])
            for k in range(K):
                occ[cur[k, 0] * W + cur[k, 1]] = k + 1
            for k in range(K):  # every robot's step against the map before the step
                i = r0 + k
                a = act[i]
                p_prev[i] = energy[i] / budget[i]
                tr, tc_ = pos[i, 0] + moves[a, 0], pos[i, 1] + moves[a, 1]
                in_map = 0 <= tr < H and 0 <= tc_ < W
                tcell = tcl[k, 0] * W + tcl[k, 1]
                own = tcell if (blk[b, k] or out[b, k]) else -1
                mv = wants[k] and not blk[b, k]
                kt, vt = tk[b, tcell], tv[b, tcell]
                touched[i, 0] = tcell
                touched_old[i, 0] = VISITED if vt else kt
                nc = mv and not vt
                if (not mv) and in_map and not vt:
                    kt = OBSTACLE
                elif nc:
                    kt = FREE
                w_cell[k, 0], w_known[k, 0], w_vis[k, 0] = tcell, kt, vt or mv
                w_drop[k, 0] = _is_mark(tcell, k, own, cur, occ, W, R)
                m = 1
                if not out[b, k]:
                    moved[i], bump[i], new_cell[i], revisit[i] = mv, not mv, nc, mv and vt
                    heading[i] = a
                    c = cost_map[i, tcl[k, 0], tcl[k, 1]] if (varying and mv) else np.float32(1.0)
                    cost_out[i] = c
                    e = energy[i] - c
                    energy[i] = e if e > 0 else np.float32(0.0)
                    steps[i] += 1
                    path[i] += mv
                    bumps[i] += not mv
                    revisits[i] += mv and vt
                    pos[i, 0], pos[i, 1] = cur[k, 0], cur[k, 1]
                else:  # an out robot keeps its counters and battery; its events are zeroed
                    moved[i] = bump[i] = new_cell[i] = revisit[i] = False
                    cost_out[i] = 0.0
                dr, dc = moves[a, 0], moves[a, 1]
                alive = True
                for t in range(1, R + 1):  # sensing ahead, stopping at an obstacle or a mate
                    sr, sc = cur[k, 0] + t * dr, cur[k, 1] + t * dc
                    alive = alive and (0 <= sr < H and 0 <= sc < W)
                    sr = min(max(sr, 0), H - 1)
                    sc = min(max(sc, 0), W - 1)
                    cell = sr * W + sc
                    mark = _is_mark(cell, k, own, cur, occ, W, R)
                    blocked = of[i, cell] or mark
                    old, vis = tk[b, cell], tv[b, cell]
                    for q in range(m - 1, -1, -1):  # this robot's own writes come first
                        if w_cell[k, q] == cell:
                            old, vis = w_known[k, q], w_vis[k, q]
                            break
                    touched[i, t] = cell
                    touched_old[i, t] = VISITED if vis else old
                    if alive and not vis:
                        w_cell[k, m], w_known[k, m], w_vis[k, m] = cell, OBSTACLE if blocked else FREE, False
                        w_drop[k, m] = mark
                        m += 1
                    alive = alive and not blocked
                n_w[k] = m
                for j in range(T):
                    first = True
                    for q in range(j):
                        if touched[i, q] == touched[i, j]:
                            first = False
                    touched_first[i, j] = first
            for k in range(K):
                occ[cur[k, 0] * W + cur[k, 1]] = 0
            for k in range(K):  # the writes, on the team's map
                for q in range(n_w[k]):
                    if not w_drop[k, q]:
                        c = w_cell[k, q]
                        v = w_vis[k, q]
                        tk[b, c], tv[b, c] = w_known[k, q], v
                        tc[b, c] = VISITED if v else w_known[k, q]
            for k in range(K):  # the union coverage (no two robots share a cell: no write twice)
                i = r0 + k
                robot_blocked[b, k] = blk[b, k]
                robot_blocks[b, k] += blk[b, k]
                team_new[b, k] = new_cell[i]
                if not moved[i]:
                    continue
                c = pos[i, 0] * W + pos[i, 1]
                who = np.int8(k)
                first = fv[b, c]
                team_n[b] += new_cell[i]
                if first >= 0 and first != who:
                    if not sh[b, c]:
                        sh[b, c] = True
                        shared_n[b] += 1
                elif first < 0:
                    fv[b, c] = who
            team_steps[b] += 1
            for j in range(r0, r0 + K):  # every row's n_visited is the team's; the t-marks follow
                n_visited[j] = team_n[b]
                cov = np.float32(n_visited[j]) / np.float32(max(n_free[j], 1))
                if t90[j] < 0 and cov >= th90:
                    t90[j] = team_steps[b]
                if t99[j] < 0 and cov >= th99:
                    t99[j] = team_steps[b]
        if not with_outcome:
            return
        _outcome(n_visited, n_free, pos, base, energy, steps, max_steps, row_out)
        for b in range(B):  # full, success, terminated, truncated of the teams
            r0 = b * K
            full = team_n[b] >= n_free[r0]
            success = full
            term = True
            horizon = max_steps[r0]
            for j in range(r0, r0 + K):
                success = success and row_out[0, j]
                term = term and (row_out[3, j] or out[b, j - r0])
                horizon = max(horizon, max_steps[j])
            team_out[0, b], team_out[1, b], team_out[2, b] = full, success, term
            team_out[3, b] = team_steps[b] >= horizon and not term
            if full and makespan[b] < 0:
                makespan[b] = team_steps[b]
            for j in range(r0, r0 + K):
                out[b, j - r0] = out[b, j - r0] or row_out[3, j]


def team_resolve(pos: torch.Tensor, target: torch.Tensor, wants: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The team occupancy rule of CPU tensors in one pass: ``(cells after the step [B, K, 2],
    blocked [B, K])`` from the cells ``pos``, the targets and the wanted moves (the same answer as
    the torch loop of :meth:`permqn.world.team.TeamWorld.step`, tested)."""
    cur = torch.empty_like(pos)
    blocked = torch.empty(wants.shape, dtype=torch.bool)
    _team_resolve(_np(pos.contiguous()), _np(target.contiguous()), _np(wants.contiguous()), _np(cur), _np(blocked))
    return cur, blocked


def team_step(team, action: torch.Tensor) -> tuple:
    """:meth:`permqn.world.team.TeamWorld.step` of CPU tensors with full communication, for a world
    that steps fused (:func:`enabled_for`), in one pass (``_team_step``). ``action``: long
    ``[B * K]``. Returns the rows' :class:`Events`, ``robot_blocked`` and ``team_new`` (bool
    ``[B, K]``) and, without a mission (``world.rules.active`` off), the outcome rows: bool
    ``[5, B * K]`` (full, at_base, empty, terminated, truncated of the rows, as :func:`outcome`) and
    ``[4, B]`` (full, success, terminated, truncated of the teams); with a mission ``None, None``
    (the caller decides the end)."""
    t, w = team, team.world
    n, K, T = w.B, team.K, 1 + w.sensor_range
    # One numpy block per dtype, one tensor per block, its rows by one unbind: a dozen separate
    # tensors and their numpy views would cost more than the kernel's work at a few hundred robots.
    flags = np.empty((11, n), dtype=np.bool_)  # moved, bump, new_cell, revisit; 5 outcome rows; 2 per robot
    floats = np.empty((2, n), dtype=np.float32)  # cost, p_prev
    touched = np.empty((n, T), dtype=np.int64)
    touched_old = np.empty((n, T), dtype=np.int8)
    touched_first = np.empty((n, T), dtype=np.bool_)
    team_out = np.empty((4, t.B), dtype=np.bool_)
    with_outcome = not w.rules.active
    f, x, r = flags, floats, flags[9:].reshape(2, t.B, K)
    c = w.kernel_consts
    state = _state_arrays(w)
    _team_step(_np(action.contiguous()), _np(t.out), K, *state[:3], *state[6:], c.th90, c.th99, w.sensor_range,
               *_team_arrays(t), with_outcome, f[0], f[1], f[2], f[3], x[0], x[1], touched, touched_old,
               touched_first, r[0], r[1], f[4:9], team_out, team_scratch(t))
    rows = torch.from_numpy(flags).unbind(0)
    cost, p_prev = torch.from_numpy(floats).unbind(0)
    ev = Events(moved=rows[0], bump=rows[1], new_cell=rows[2], revisit=rows[3], cost=cost, p_prev=p_prev,
                touched=torch.from_numpy(touched), touched_old=torch.from_numpy(touched_old),
                touched_first=torch.from_numpy(touched_first))
    blocked, team_new = rows[9].view(t.B, K), rows[10].view(t.B, K)
    if not with_outcome:
        return ev, blocked, team_new, None, None
    return ev, blocked, team_new, rows[4:9], torch.from_numpy(team_out).unbind(0)


def team_scratch(t) -> tuple:
    """The scratch arrays of ``_team_step`` for team ``t`` (actions, blocked moves, the robots'
    cells of one team, all 0 between steps), allocated once per shape: fresh arrays every step cost
    page faults at many robots."""
    n, K, HW = t.world.B, t.K, t.H * t.W
    cached = getattr(t, "_kernel_scratch", None)
    if cached is None or cached[0] != (n, K, HW):
        arrays = (np.empty(n, dtype=np.int64), np.empty((t.B, K), dtype=np.bool_), np.zeros(HW, dtype=np.int32))
        cached = t._kernel_scratch = ((n, K, HW), arrays)
    return cached[1]


def _team_arrays(t) -> tuple:
    """The team-state arguments of ``_team_step`` after the world's, as numpy views cached while the
    team keeps the same tensors (as :func:`_state_arrays`)."""
    w = t.world
    tensors = (w.max_steps, w.base, t.team_known, t.team_visited, t.team_codes, t.first_visitor, t.shared, t.shared_n,
               t.team_n, t.team_steps, t.robot_blocks, t.makespan)
    cached = t.kernel_views
    if (cached is None or not all(map(operator.is_, cached[0], tensors))
            or cached[1][0].ctypes.data != tensors[0].data_ptr()):
        cached = t.kernel_views = (tensors, tuple(_np(x) for x in tensors))
    return cached[1]


def observe(builder, home, guide_moves, out: torch.Tensor) -> None:
    """See ``_observe``: :meth:`ObservationBuilder.observe` of CPU tensors into ``out`` (contiguous
    uint8 ``[B, C, L, L]``); ``home`` is the ``home_distance`` fraction (float32 ``[B]``) or None."""
    b, t = builder, builder.kernel_tables
    w = b.world
    moves = t.no_moves if guide_moves is None else _np(guide_moves.contiguous())
    home = _np(w.energy) if home is None else _np(home.float().contiguous())  # (read only with obs_home)
    _observe(_np(b.src), b.R, _np(w.pos), _np(w.base), w.W, t.pos_lut, 1 + len(b.centred), _np(w.energy),
             _np(w.budget), _np(w.steps), _np(w.max_steps), home, t.n_groups, t.group, t.const_roff,
             t.kind, t.key_channel0, t.key_channels, t.ov_a, t.ov_b, t.ov_h, t.ov_chan,
             -1 if guide_moves is None else t.guide_ch, t.guide_px, moves, _np(out))


def reward_constants(cfg) -> np.ndarray:
    """The constants ``_reward_terms`` reads, from a :class:`permqn.common.config.RewardConfig`, each rounded
    to float32 as torch rounds a Python number it multiplies a float32 tensor by."""
    w = list(cfg.constant_weights) if not cfg.energy_aware else [0.0, 0.0, 0.0]
    vals = [cfg.decay_factor, cfg.period, cfg.path_sign, cfg.path_k, cfg.a1, cfg.b1, cfg.c2, cfg.energy_k, cfg.n,
            cfg.k1, cfg.k2, cfg.weight_gamma, cfg.weight_epsilon, cfg.eta1, cfg.eta2, cfg.eta3, *w,
            cfg.revisit_penalty, cfg.bump_penalty, cfg.coverage_bonus, cfg.return_bonus, cfg.empty_battery_penalty,
            cfg.guide_shaping]
    return np.asarray(vals, dtype=np.float32).astype(np.float64)


def reward_terms(cfg, consts: np.ndarray, *, new_cell, revisit, bump, steps, path, p, p_prev, full, at_base,
                 empty, guide_dist_prev=None, guide_dist=None) -> torch.Tensor:
    """See ``_reward_terms``: float32 ``[10, B]``, the rows of ``REWARD_PART_KEYS`` then the reward."""
    B = p.shape[0]
    out = torch.empty(10, B, dtype=torch.float32)
    shaping = cfg.guide_shaping > 0
    gp = _np(guide_dist_prev.contiguous()) if shaping else _np(steps)
    gd = _np(guide_dist.contiguous()) if shaping else _np(steps)
    c = lambda t: _np(t.contiguous())  # noqa: E731
    _reward_terms(c(new_cell), c(revisit), c(bump), c(steps), c(path), c(p), c(p_prev), c(full), c(at_base),
                  c(empty), gp, gd, consts, cfg.coverage_modulation == "periodic",
                  cfg.path_length_mode == "cumulative", cfg.energy_mode == "delta", bool(cfg.energy_aware), shaping,
                  _np(out))
    return out


#: The counters :func:`readouts` copies, in the order of its ``ints`` rows after the state.
READOUT_STATS = ("step_count", "path_length", "bumps", "revisits", "n_visited", "n_free", "t90", "t99")


def readouts(world, packed: bool) -> dict:
    """The env glue's read-outs (:meth:`permqn.envs.coverage.CoverageEnv._observe`) in one pass: ``free_unvisited``
    ``[B, 4]``, ``state`` ``[B]``, ``position`` and ``base`` ``[B, 2]``, ``battery``, ``energy``,
    ``coverage``, ``energy_used`` and the :data:`READOUT_STATS` counters ``[B, 1]``, each a
    contiguous row of one of three blocks."""
    w = world
    B = w.B
    free = torch.empty(B, 4, dtype=torch.bool)
    ints = torch.empty(1 + len(READOUT_STATS), B, dtype=torch.long)
    floats = torch.empty(4, B, dtype=torch.float32)
    where = torch.empty(2, B, 2, dtype=torch.long)
    counters = (w.steps, w.path, w.bumps, w.revisits, w.n_visited, w.n_free, w.t90, w.t99)
    _readouts(_np(w.pos), _np(w.base), _np(w.codes), w.moves_np, packed, _np(w.energy), _np(w.budget),
              *[_np(t) for t in counters], _np(free), _np(ints), _np(floats), _np(where))
    out = {"free_unvisited": free, "state": ints[0], "position": where[0], "base": where[1]}
    for k, key in enumerate(("battery", "energy", "coverage", "energy_used")):
        out[key] = floats[k].view(B, 1)
    for k, key in enumerate(READOUT_STATS):
        out[key] = ints[1 + k].view(B, 1)
    return out


def outcome(world) -> tuple[torch.Tensor, ...]:
    """``(full, at_base, empty, terminated, truncated)`` of :meth:`World.outcome` without a mission."""
    w = world
    out = torch.empty(5, w.B, dtype=torch.bool)
    _outcome(_np(w.n_visited), _np(w.n_free), _np(w.pos), _np(w.base), _np(w.energy), _np(w.steps),
             _np(w.max_steps), _np(out))
    return out[0], out[1], out[2], out[3], out[4]


def stagnation_update(detector, new_cell: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
    """:meth:`permqn.paper.memory.StagnationDetector.update` of CPU tensors in one pass, in place."""
    d = detector
    out = torch.empty(d.batch, dtype=torch.bool)
    _stagnation_update(_np(d.keys), _np(d.since_new), d.pointer, _np(new_cell.contiguous()),
                       _np(key.contiguous()), d.window, d.repeat_limit, _np(out))
    d.pointer = (d.pointer + 1) % d.window
    return out


def nearest_moves(known: torch.Tensor, visited: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`permqn.world.search.nearest_target_moves` of CPU tensors (``known`` int8 and ``visited``
    bool ``[B, H, W]``, ``pos`` long ``[B, 2]``), one exact breadth-first search per robot: a near
    target costs a few cells whatever the map's size."""
    B = known.shape[0]
    moves = torch.empty(B, 4, dtype=torch.bool)
    dist = torch.empty(B, dtype=torch.long)
    nearest_moves_np(_np(known), _np(visited), _np(pos.contiguous()), _np(moves), _np(dist))
    return moves, dist


def label_cover(obstacle: np.ndarray, start: np.ndarray, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(cover, n_free)`` of every map of ``obstacle`` ``[n, H, W]`` (bool): the free component
    holding ``start[m]`` (flat cell, -1 = the largest one; the first in row-major order on a tie,
    as :func:`permqn.world.components.label_maps` picks it) and its size. ``threads`` split the maps."""
    n, H, W = obstacle.shape
    flat = np.ascontiguousarray(obstacle).reshape(n, H * W)
    cover = np.empty((n, H * W), dtype=bool)
    n_free = np.empty(n, dtype=np.int64)
    start = np.ascontiguousarray(start, dtype=np.int64)
    chunks = _chunks(n, threads)
    if len(chunks) == 1:
        _label_cover(flat, H, W, start, cover, n_free)
    else:
        _in_threads(lambda lo, hi: _label_cover(flat[lo:hi], H, W, start[lo:hi], cover[lo:hi], n_free[lo:hi]), chunks)
    return cover.reshape(n, H, W), n_free


def label_flat(obstacle: np.ndarray, H: int, W: int, start: np.ndarray, cover: np.ndarray,
               n_free: np.ndarray) -> None:
    """:func:`label_cover` of flat ``[n, H * W]`` maps into given output arrays, in this thread."""
    _label_cover(obstacle, H, W, start, cover, n_free)


def kth_cells(cover: np.ndarray, ks: np.ndarray, threads: int = 1) -> np.ndarray:
    """Flat index of the ``ks[m]``-th True cell (row-major) of every map of ``cover``."""
    n = cover.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    flat = cover.reshape(n, -1)
    ks = np.ascontiguousarray(ks, dtype=np.int64)
    chunks = _chunks(n, threads)
    if len(chunks) == 1:
        _kth_cells(flat, ks, out)
    else:
        _in_threads(lambda lo, hi: _kth_cells(flat[lo:hi], ks[lo:hi], out[lo:hi]), chunks)
    return out


def _chunks(n: int, threads: int) -> list[tuple[int, int]]:
    threads = max(1, min(int(threads), n // 64 or 1))  # small batches: one call
    step = max(1, -(-n // threads))
    return [(lo, min(n, lo + step)) for lo in range(0, n, step)] or [(0, 0)]


def _in_threads(fn, chunks) -> None:
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(chunks)) as pool:  # the kernels release the GIL
        for f in [pool.submit(fn, lo, hi) for lo, hi in chunks]:
            f.result()


def world_step(world, action: torch.Tensor):
    """:meth:`World.step` for a world without dock or dynamic obstacles on the CPU (see the module
    docstring); returns the same :class:`permqn.world.core.Events`."""
    w = world
    B, K = w.B, 1 + w.sensor_range
    flags = torch.empty(4, B, dtype=torch.bool)  # moved, bump, new_cell, revisit
    floats = torch.empty(2, B, dtype=torch.float32)  # cost, p_prev
    touched = torch.empty(B, K, dtype=torch.long)
    touched_old = torch.empty(B, K, dtype=torch.int8)
    touched_first = torch.empty(B, K, dtype=torch.bool)
    f, x = _np(flags), _np(floats)
    c = w.kernel_consts
    _world_step(_np(action.contiguous()), *_state_arrays(w), c.th90, c.th99, w.sensor_range,
                f[0], f[1], f[2], f[3], x[0], x[1], _np(touched), _np(touched_old), _np(touched_first), 0, B)
    return Events(moved=flags[0], bump=flags[1], new_cell=flags[2], revisit=flags[3], cost=floats[0],
                  p_prev=floats[1], touched=touched, touched_old=touched_old, touched_first=touched_first)


def _state_arrays(w) -> tuple:
    """The world-state arguments of ``_world_step``, as numpy views cached while the world keeps
    the same tensors (a test or a reset that replaces one gets fresh views)."""
    tensors = (w.pos, w.obstacle, w.known, w.visited, w.codes, w.cost if w.varying_cost else w.kernel_consts.no_cost,
               w.energy, w.budget, w.heading, w.steps, w.path, w.bumps, w.revisits, w.n_visited, w.n_free,
               w.t90, w.t99)
    cached = w.kernel_views
    # identity, and the same memory (a deep copy keeps identities in its memo but not the memory)
    if (cached is None or not all(map(operator.is_, cached[0], tensors))
            or cached[1][0].ctypes.data != tensors[0].data_ptr()):
        arrays = [_np(t) for t in tensors]
        arrays[1:1] = [w.moves_np]
        arrays[7:7] = [w.varying_cost]
        cached = w.kernel_views = (tensors, tuple(arrays))
    return cached[1]


def obs_update(builder, cells: torch.Tensor, old: torch.Tensor, first: torch.Tensor) -> None:
    """:meth:`ObservationBuilder.update` of every robot (``idx=None``) on the CPU."""
    b, t = builder, builder.kernel_tables
    w = b.world
    _obs_update(_np(cells.contiguous()), _np(old.contiguous()), _np(first.contiguous()), _np(w.codes.view(-1)),
                w.H * w.W, t.cell_lut, t.delta_lut, t.chan3, _np(b.counts), b.Rc, _np(b.lut),
                t.lut_max, t.lut_off, _np(b.src), b.R, _np(b.kpad), b.Pk, t.k25, t.p5)
