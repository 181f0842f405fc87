"""The multi-scale observation (the network input): a view of the world, kept up to date incrementally.

``"observation"`` is uint8 ``[C, L, L]`` (0-255 for fractions 0-1) and does not depend on the map
size: for each scale ``s`` of ``obs_scales`` a robot-centred ``L x L`` view of ``s x s`` blocks
(``s = 1`` is the raw local crop), plus, with ``obs_global``, the whole map pooled to ``L x L``.
Channels, in order (see :func:`observation_channels`):

* per robot-centred scale: known-free fraction, known-obstacle fraction (off-map counts as
  obstacle), visited fraction, base-in-block;
* scale 1 only: frontier (known free cell with an unknown 4-neighbour);
* global view: known-free, known-obstacle, visited, robot-in-block, base-in-block;
* with ``obs_guide``: ``guide``, 255 at the robot's 4-neighbours that start a shortest known path
  to the nearest target (:mod:`permqn.world.guide`);
* with ``obs_home``: ``home_distance``, a constant plane, the shortest known path home as a fraction
  of the battery's capacity (1 when no known path leads home; :class:`permqn.world.missions.HomeDistance`);
* two constant planes: battery fraction and step fraction (steps / max_steps).

How it is fast. Every view is *rendered* (already uint8) into one flat byte buffer, per robot and
padded by ``L // 2`` cells of "off-map" (known obstacle) around the grid, and kept up to date
incrementally: a step changes the knowledge of at most ``2 + sensor_range`` cells, so it updates the
integer block counts of every pooled scale with one ``index_add_``, re-renders the touched blocks
through a lookup table (count -> byte, computed by the same float ops as a from-scratch
observation), and re-renders the full-resolution planes (free, obstacle, visited, frontier) at the
touched cells and their neighbours. The observation of a step is then *one* row gather: each of its
``C x L`` rows is ``L`` consecutive bytes of that buffer (a crop row of a rendered view, a row of a
constant byte for the battery and step planes, or a zero row), read by one ``index_select`` into the
output; the few single pixels (base, robot, guide) are set by one scatter. On the CPU
:func:`permqn.world.kernels.observe` writes the same bytes in one compiled pass per robot (the rows by
8-byte moves, the zero planes by ``memset``, the ``s1`` key expanded 8 pixels at a time). The cost of
a step is independent of the map's size.

Coarse views use world-aligned blocks (block ``(r // s, c // s)``).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch

from permqn.world import kernels
from permqn.world.cells import FREE, MOVES, OBSTACLE, UNKNOWN, VISITED


def observation_channels(obs_scales: Sequence[int], obs_global: bool, obs_guide: bool = False,
                         obs_home: bool = False) -> list[str]:
    """Names of the observation channels, in order, for the given view settings."""
    names = []
    for s in obs_scales:
        names += [f"s{s}/free", f"s{s}/obstacle", f"s{s}/visited", f"s{s}/base"]
        if s == 1:
            names.append("s1/frontier")
    if obs_global:
        names += ["global/free", "global/obstacle", "global/visited", "global/robot", "global/base"]
    if obs_guide:
        names.append("guide")
    if obs_home:
        names.append("home_distance")
    names += ["battery", "step_fraction"]
    return names


def pool_from_scratch(known: torch.Tensor, visited: torch.Tensor, s: int) -> torch.Tensor:
    """Free / obstacle / visited cell counts of every ``s x s`` block, float ``[B, 3, ceil(H/s), ceil(W/s)]``.

    Visited cells carry the FREE code in ``known``, so channel 0 counts them as known free."""
    chans = torch.stack([known == FREE, known == OBSTACLE, visited], 1).float()
    return torch.nn.functional.avg_pool2d(chans, s, s, ceil_mode=True, divisor_override=1)


def crop_neighbour_pixels(crop: int) -> list[int]:
    """Flat pixel indices of the crop centre's 4-neighbours in action order (up, down, left, right):
    where the single-pixel move channels (``guide``, ``home_guide``) mark their moves."""
    h = crop // 2
    return [(h - 1) * crop + h, (h + 1) * crop + h, h * crop + h - 1, h * crop + h + 1]


def _to_byte(fraction: torch.Tensor) -> torch.Tensor:
    """Fractions in ``[0, 1]`` (float32) to observation bytes, exactly as the planes are quantised."""
    return (fraction * 255).round_().to(torch.uint8)


#: Per known-map code: (free, obstacle, visited) contributions to a block's counts.
_CONTRIB = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 1]], dtype=torch.int32)


class KernelTables(NamedTuple):
    """The builder's lookup tables as numpy arrays, read by the compiled CPU kernels
    (:func:`permqn.world.kernels.observe` and :func:`permqn.world.kernels.obs_update`); views of the
    builder's torch tables, built once.

    The whole observation (``observe``): ``pos_lut`` (per grid cell: row starts and overlay blocks),
    ``n_groups``, ``group`` and ``const_roff`` (the row gather), ``kind`` (per channel: 0 rows copied,
    1 zero filled, 2 left to the ``s1`` expansion), ``key_channel0`` and ``key_channels`` (the ``s1``
    expansion), ``ov_a`` / ``ov_b`` / ``ov_h`` / ``ov_chan`` (the single-pixel overlays), ``guide_ch``
    and ``guide_px`` (the guide pixels), ``no_moves`` (no guide: all False ``[B, 4]``). The
    incremental update (``obs_update``): ``cell_lut``, ``delta_lut``, ``chan3``, ``lut_max``,
    ``lut_off``, ``k25``, ``p5``.
    """

    pos_lut: np.ndarray
    n_groups: int
    group: np.ndarray
    const_roff: np.ndarray
    kind: np.ndarray
    key_channel0: int
    key_channels: np.ndarray
    ov_a: np.ndarray
    ov_b: np.ndarray
    ov_h: np.ndarray
    ov_chan: np.ndarray
    guide_ch: int
    guide_px: np.ndarray
    no_moves: np.ndarray
    cell_lut: np.ndarray
    delta_lut: np.ndarray
    chan3: np.ndarray
    lut_max: np.ndarray
    lut_off: np.ndarray
    k25: np.ndarray
    p5: np.ndarray


class ObservationBuilder:
    """Builds the observation of a :class:`permqn.world.core.World` (see the module docstring).

    Args:
        world: the world it views.
        obs_crop: side ``L`` of each view (odd, >= 3).
        obs_scales: block sizes of the robot-centred views.
        obs_global: add the whole-map pooled view.
        obs_guide: add the guide channel (its moves are passed to :meth:`observe`).
        obs_home: add the ``home_distance`` plane (its fraction is passed to :meth:`observe`).

    With the compiled CPU kernels (``fused``), :attr:`kernel_tables` holds the numpy tables they read
    (:class:`KernelTables`); else it is ``None``.
    """

    def __init__(self, world, obs_crop: int, obs_scales: Sequence[int], obs_global: bool, obs_guide: bool,
                 obs_home: bool = False):
        self.world = world
        B, H, W, dev = world.B, world.H, world.W, world.device
        L = int(obs_crop)
        self.L, self.half = L, L // 2
        self.obs_scales = tuple(int(s) for s in obs_scales)
        self.obs_global, self.obs_guide = bool(obs_global), bool(obs_guide)
        self.global_scale = max(1, math.ceil(max(H, W) / L)) if obs_global else None
        self.obs_home = bool(obs_home)
        self.channel_names = observation_channels(self.obs_scales, self.obs_global, self.obs_guide, self.obs_home)
        self.n_channels = len(self.channel_names)
        self.device = dev
        self._buffers(B, H, W)
        self._templates(H, W)
        self._update_tables(W)
        self._row_gather()
        self._cell_tables(B, H, W)
        self._py_tables: Optional[dict] = None  # built by _py() on the first small-batch observe
        self.fused = kernels.on(dev)
        self.kernel_tables: Optional[KernelTables] = self._kernel_tables(B) if self.fused else None

    # ------------------------------------------------------------------------------------------
    # construction steps
    # ------------------------------------------------------------------------------------------

    def _buffers(self, B: int, H: int, W: int) -> None:
        """The layout of one robot's segment (pooled scales: counts and bytes, then the s1 planes) and
        the rendered buffers: ``src`` (bytes, then a row of each constant byte), ``counts``, ``kpad``."""
        L, half, dev = self.L, self.half, self.device
        pooled = sorted({s for s in self.obs_scales if s > 1} | ({self.global_scale} if self.obs_global else set()))
        self.pool_scales = pooled
        self.geom = {}  # s -> (offset in segment, Hs, Ws, Hp, Wp)
        off = 0
        for s in pooled:
            Hs, Ws = -(-H // s), -(-W // s)
            Hp, Wp = max(Hs + 2 * half, half + L), max(Ws + 2 * half, half + L)
            self.geom[s] = (off, Hs, Ws, Hp, Wp)
            off += 3 * Hp * Wp
        self.Rc = off  # count cells per robot
        self.Hp1, self.Wp1 = H + 2 * half, W + 2 * half
        self.R = off + self.Hp1 * self.Wp1  # bytes per robot
        self.const_base = B * self.R
        self.src = torch.zeros(self.const_base + 256 * L, dtype=torch.uint8, device=dev)
        self.src[self.const_base:] = torch.arange(256, dtype=torch.uint8, device=dev).repeat_interleave(L)
        self.rows = self.src.unfold(0, L, 1)  # every L consecutive bytes of the buffer, as a row
        # Block counts reach s * s: int16 while that fits (half the memory traffic of int32).
        self.count_dtype = torch.int16 if max([s * s for s in pooled], default=0) <= 32767 else torch.int32
        self.counts = torch.zeros(B * max(self.Rc, 1), dtype=self.count_dtype, device=dev)
        # Known-map codes with a two-cell OBSTACLE border, [B, H + 4, W + 4] flat: the full-resolution
        # renderer reads the neighbours of a cell's neighbours with constant offsets (no clamps, no masks).
        self.Wk = W + 4
        self.Pk = (H + 4) * (W + 4)
        self.kpad = torch.full((B * self.Pk,), OBSTACLE, dtype=torch.int8, device=dev)
        self._robot_k = torch.arange(B, device=dev) * self.Pk

    def _templates(self, H: int, W: int) -> None:
        """Templates of a fresh episode's segment when every cell is inside the map (obstacle counts
        of the padding and of partial blocks, which count as obstacle, and their bytes) and the
        count -> byte lookup tables of the pooled scales."""
        half, dev = self.half, self.device
        tmpl_counts = torch.zeros(max(self.Rc, 1), dtype=torch.int32)
        tmpl_bytes = torch.zeros(self.R, dtype=torch.uint8)
        luts, lut_off = [], []
        n_lut = 0
        for s in self.pool_scales:
            o, Hs, Ws, Hp, Wp = self.geom[s]
            rows = torch.clamp(H - torch.arange(0, H, s), max=s)
            cols = torch.clamp(W - torch.arange(0, W, s), max=s)
            area = rows[:, None] * cols[None, :]
            obst = torch.full((Hp, Wp), s * s, dtype=torch.int32)
            obst[half: half + Hs, half: half + Ws] = (s * s - area).int()
            tmpl_counts[o + Hp * Wp: o + 2 * Hp * Wp] = obst.flatten()
            lut = _to_byte(torch.arange(s * s + 1, dtype=torch.float32) / float(s * s))
            tmpl_bytes[o + Hp * Wp: o + 2 * Hp * Wp] = lut[obst.flatten().long()]
            luts.append(lut)
            lut_off.append(n_lut)
            n_lut += s * s + 1
        # Full resolution: one byte per cell, its known-map code + 4 if it has an unknown 4-neighbour.
        key1 = torch.full((self.Hp1, self.Wp1), OBSTACLE, dtype=torch.uint8)
        key1[half: half + H, half: half + W] = UNKNOWN
        tmpl_bytes[self.Rc:] = key1.flatten()
        self.tmpl_counts = tmpl_counts.to(dev, self.count_dtype)
        self.tmpl_bytes = tmpl_bytes.to(dev)
        self.lut = torch.cat(luts).to(dev) if luts else torch.zeros(1, dtype=torch.uint8, device=dev)
        self.lut_off = torch.tensor(lut_off, dtype=torch.long, device=dev)
        self.lut_max = torch.tensor([s * s for s in self.pool_scales], dtype=torch.long, device=dev)

    def _update_tables(self, W: int) -> None:
        """The tables of the incremental :meth:`update`: count changes per code change, the pooled
        scales' geometry as tensors, the s1 planes per key, the offsets of a cell's neighbours."""
        dev, pooled = self.device, self.pool_scales
        self.contrib = _CONTRIB.to(dev)
        # Count change per (old code, new code) pair, row old * 4 + new.
        self._delta_lut = (_CONTRIB[None, :, :] - _CONTRIB[:, None, :]).reshape(16, 3).to(dev, self.count_dtype)
        # Per scale: (offset, Hp*Wp, Wp, s, pad) as tensors for the update.
        self._scale_s = torch.tensor(pooled, dtype=torch.long, device=dev)
        self._scale_off = torch.tensor([self.geom[s][0] for s in pooled], dtype=torch.long, device=dev)
        self._scale_wp = torch.tensor([self.geom[s][4] for s in pooled], dtype=torch.long, device=dev)
        self._scale_plane = torch.tensor([self.geom[s][3] * self.geom[s][4] for s in pooled], dtype=torch.long,
                                         device=dev)
        # s1 planes per known-map code (+4 when a frontier): free, obstacle, visited, frontier bytes.
        key_lut = torch.zeros(8, 4, dtype=torch.uint8)
        for key in range(8):
            code, frontier = key % 4, key // 4
            key_lut[key] = torch.tensor([code in (FREE, VISITED), code == OBSTACLE, code == VISITED,
                                         frontier and code in (FREE, VISITED)], dtype=torch.uint8) * 255
        self._key_planes = [key_lut[:, p].contiguous().to(dev) for p in range(4)]
        nb5 = torch.cat([torch.zeros(1, 2, dtype=torch.long), MOVES])
        self._nb5 = nb5.to(dev)  # a cell and its 4-neighbours
        k5 = nb5[:, 0] * (W + 4) + nb5[:, 1]
        self._k5 = k5.to(dev)  # [5] offsets in kpad
        # [5 * 5]: each of the 5 cells, then its 4-neighbours (the frontier test reads them).
        self._k25 = (k5[:, None] + torch.cat([torch.zeros(1, dtype=torch.long), k5[1:]])[None, :]).reshape(-1).to(dev)
        self._p5 = (nb5[:, 0] * self.Wp1 + nb5[:, 1]).to(dev)  # [5] offsets in the full-resolution plane
        self._moves = MOVES.to(dev)

    def _row_gather(self) -> None:
        """The row gather's channel layout: per channel a source group and a constant offset, and
        the single-pixel overlays (``(kind, s, channel)``).

        Groups: 0 zero row, 1 battery, 2 step fraction, 3 s1, 4 global, 5+ pooled centred scales,
        then (with obs_home) the home-distance constant plane."""
        L, half, dev = self.L, self.half, self.device
        group, const, roff, overlays = [], [], [], []
        zero_row = self.const_base
        ar_L = torch.arange(L)

        def add(g, c0, wp):
            group.append(g)
            const.append(c0)
            roff.append(ar_L * wp)

        ch = 0
        self.centred = []
        self._s1_channel = None
        for s in self.obs_scales:
            if s == 1:
                # The key rows land in the free channel and are expanded to the 4 planes in place.
                self._s1_channel = ch
                add(3, self.Rc, self.Wp1)
                for _ in range(4):
                    add(0, zero_row, 0)
                overlays.append(("base", 1, ch + 3))
                ch += 5
            else:
                o, Hs, Ws, Hp, Wp = self.geom[s]
                g = 5 + len(self.centred)
                self.centred.append(s)
                for p in (0, 1, 2):
                    add(g, o + p * Hp * Wp, Wp)
                add(0, zero_row, 0)
                overlays.append(("base", s, ch + 3))
                ch += 4
        if self.obs_global:
            gs = self.global_scale
            o, Hs, Ws, Hp, Wp = self.geom[gs]
            for p in (0, 1, 2):
                add(4, o + p * Hp * Wp + half * Wp + half, Wp)
            add(0, zero_row, 0)
            add(0, zero_row, 0)
            overlays.append(("grobot", gs, ch + 3))
            overlays.append(("gbase", gs, ch + 4))
            ch += 5
        self.guide_channel = None
        if self.obs_guide:
            self.guide_channel = ch
            add(0, zero_row, 0)
            ch += 1
        if self.obs_home:
            add(5 + len(self.centred), self.const_base, 0)
            ch += 1
        add(1, self.const_base, 0)
        add(2, self.const_base, 0)
        assert ch + 2 == self.n_channels
        self._group = torch.tensor(group, dtype=torch.long, device=dev)
        self._const = torch.tensor(const, dtype=torch.long, device=dev)
        self._roff = torch.stack(roff).to(dev)  # [C, L]
        self._overlays = overlays
        self._chan_px = torch.tensor([c for _, _, c in overlays], dtype=torch.long, device=dev) * (L * L)
        self._const_roff = self._const[:, None] + self._roff  # [C, L]

    def _cell_tables(self, B: int, H: int, W: int) -> None:
        """Per-robot offsets and the per-grid-cell lookups: the observation's (row starts, overlay
        blocks, overlay coefficients) and the update's (a cell's block at every pooled scale, its
        kpad and plane offsets)."""
        L, half, dev, overlays = self.L, self.half, self.device, self._overlays
        self._robot_base = torch.arange(B, device=dev) * self.R
        self._robot_count = torch.arange(B, device=dev) * self.Rc
        self._obs_stride = self.n_channels * L * L
        self._obs_base = torch.arange(B, device=dev) * self._obs_stride
        # Overlay pixel (i, j) = a * (base // s) + b * (robot // s) + h, per overlay.
        coef = {"base": (1, -1, half), "gbase": (1, 0, 0), "grobot": (0, 1, 0)}
        # Per grid cell: its row start in the s1 plane and in every centred scale's planes (relative to
        # the robot's segment), then (row // s, col // s) for every overlay's s; int32 [H * W, 1 + S + 2 * O].
        rr, cc = torch.arange(H).repeat_interleave(W), torch.arange(W).repeat(H)
        cols = [rr * self.Wp1 + cc] + [(rr // s) * self.geom[s][4] + cc // s for s in self.centred]
        for _, s, _ in overlays:
            cols += [rr // s, cc // s]
        self._pos_lut = torch.stack(cols, 1).int().to(dev)
        for k, name in enumerate(("_ov_a", "_ov_b", "_ov_h")):
            setattr(self, name, torch.tensor([coef[kind][k] for kind, _, _ in overlays], dtype=torch.long,
                                             device=dev))
        self._chan3 = torch.arange(3, device=dev)[:, None] * self._scale_plane  # [3, S]
        # Per grid cell (flat row * W + col): its block in every pooled scale's counts (with the scale's
        # offset), its offset in kpad and in the full-resolution plane; int32 [H * W, S + 2].
        cols = [(rr // s + half) * self.geom[s][4] + (cc // s + half) + self.geom[s][0] for s in self.pool_scales]
        cols += [(rr + 2) * self.Wk + (cc + 2), self.Rc + (rr + half) * self.Wp1 + (cc + half)]
        self._cell_lut = torch.stack(cols, 1).int().to(dev)
        self._all_cell_off = (torch.arange(B, device=dev) * (H * W))[:, None]
        self._all_rcount = self._robot_count[:, None, None]
        self._all_rbase = self._robot_base[:, None, None]
        self._all_rk = self._robot_k[:, None]
        if self.obs_guide:
            self._guide_px = torch.tensor(crop_neighbour_pixels(L), device=dev)

    def _kernel_tables(self, B: int) -> KernelTables:
        """The numpy copies of the lookup tables the compiled CPU kernels read (CPU tensors only)."""
        # the s1 expansion's planes: obstacle, visited, frontier, then the key's own (free) channel
        c1 = -1 if self._s1_channel is None else self._s1_channel
        key_channels = np.array([c1 + 1, c1 + 2, c1 + 4, c1], dtype=np.int64)
        # per channel 0 = rows copied, 1 = zero filled, 2 = left to the s1 expansion
        kind = (self._group == 0).to(torch.int8)
        if self._s1_channel is not None:
            kind[key_channels[:3]] = 2
        return KernelTables(
            pos_lut=self._pos_lut.numpy(), n_groups=5 + len(self.centred) + int(self.obs_home),
            group=self._group.numpy(), const_roff=self._const_roff.numpy(), kind=kind.numpy(),
            key_channel0=c1, key_channels=key_channels,
            ov_a=self._ov_a.numpy(), ov_b=self._ov_b.numpy(), ov_h=self._ov_h.numpy(),
            ov_chan=np.array([c for _, _, c in self._overlays], dtype=np.int64),
            guide_ch=-1 if self.guide_channel is None else self.guide_channel,
            guide_px=self._guide_px.numpy() if self.obs_guide else np.zeros(4, dtype=np.int64),
            no_moves=np.zeros((B, 4), dtype=np.bool_),
            cell_lut=self._cell_lut.numpy(), delta_lut=self._delta_lut.numpy(), chan3=self._chan3.numpy().copy(),
            lut_max=self.lut_max.numpy(), lut_off=self.lut_off.numpy(), k25=self._k25.numpy(), p5=self._p5.numpy(),
        )

    # ------------------------------------------------------------------------------------------
    # keeping the rendered views up to date
    # ------------------------------------------------------------------------------------------

    def reset(self, idx: torch.Tensor) -> None:
        """Fresh-episode segments for the robots ``idx`` (before any cell is known; see :meth:`update`)."""
        seg = self.src[: self.const_base].view(-1, self.R)
        kp = self.kpad.view(-1, self.world.H + 4, self.Wk)
        if idx.numel() == self.world.B:  # the whole batch: plain copies
            seg.copy_(self.tmpl_bytes.expand_as(seg))
            kp[:, 2:-2, 2:-2] = (~self.world.inside).to(torch.int8) * OBSTACLE
            if self.Rc:
                cnt = self.counts.view(-1, self.Rc)
                cnt.copy_(self.tmpl_counts.expand_as(cnt))
            return
        seg[idx] = self.tmpl_bytes
        kp[idx, 2:-2, 2:-2] = (~self.world.inside[idx]).to(torch.int8) * OBSTACLE
        if self.Rc:
            self.counts.view(-1, self.Rc)[idx] = self.tmpl_counts

    def update(self, idx: Optional[torch.Tensor], cells: torch.Tensor, old: torch.Tensor, first: torch.Tensor) -> None:
        """Re-render after the knowledge of ``cells`` (long ``[n, K]``, flat ``row * W + col``) changed.

        ``old`` holds their known-map codes before the change and ``first`` is False on repeats;
        ``idx`` (``None`` = all robots) names the robots of the rows. Flat ``take`` / ``put_`` only
        (no advanced indexing: its per-call cost dominates at these sizes)."""
        if idx is None and self.fused:
            kernels.obs_update(self, cells, old, first)
            return
        w = self.world
        W = w.W
        n, K = cells.shape
        if idx is None:
            cell_off, rcount, rbase, rk = self._all_cell_off, self._all_rcount, self._all_rbase, self._all_rk
        else:
            cell_off = (idx * (w.H * W))[:, None]
            rcount = self._robot_count[idx][:, None, None]
            rbase = self._robot_base[idx][:, None, None]
            rk = self._robot_k[idx][:, None]
        at_w = cells + cell_off
        # Known-map code with visited = VISITED (a visited cell is known FREE = 1, VISITED = 3).
        new = w.codes.view(-1).take(at_w).long()
        S = len(self.pool_scales)
        # Per touched cell, from one lookup: its block at every pooled scale, its kpad and plane offsets.
        where = self._cell_lut.index_select(0, cells.view(-1)).view(n, K, S + 2)
        if S:
            # delta[n, K, 3] of the (free, obstacle, visited) counts, zero on repeated cells.
            delta = self._delta_lut.index_select(0, (old.long() * 4 + new).view(-1)).view(n, K, 3)
            delta = delta * first[..., None]
            at = (where[:, :, None, :S] + self._chan3).view(n, -1)  # [n, K * 3 * S]
            cnt_idx = (at + rcount.view(n, 1)).view(-1)
            self.counts.index_add_(0, cnt_idx, delta[..., None].expand(n, K, 3, S).reshape(-1))
            cnt = self.counts.take(cnt_idx).long().view(n, K * 3, S)
            lut_i = torch.minimum(cnt.clamp_(min=0), self.lut_max) + self.lut_off
            self.src.put_((at + rbase.view(n, 1)).view(-1), self.lut.take(lut_i.view(-1)))
        # Full resolution: the touched cells and their neighbours (frontier depends on neighbours).
        kat = rk + where[..., S]  # [n, K]
        self.kpad.put_(kat, new.to(torch.int8))
        k25 = self.kpad.take(kat[..., None] + self._k25).view(n, K, 5, 5)  # [cell, 4-neighbours of it]
        key = k25[..., 0].long() + 4 * (k25[..., 1:] == UNKNOWN).any(-1).long()
        px = rbase.view(n, 1) + where[..., S + 1]
        self.src.put_(px[..., None] + self._p5, key.to(torch.uint8))

    def rebuild(self, idx: torch.Tensor) -> None:
        """Render the robots ``idx`` from scratch from the world's known map (after direct edits of
        the state, or maps with off-map cells inside the grid)."""
        w = self.world
        H, W, half = w.H, w.W, self.half
        n = idx.numel()
        if n == 0:
            return
        known, visited = w.known[idx], w.visited[idx]
        seg = self.src[: self.const_base].view(-1, self.R)
        cnts = self.counts.view(-1, self.Rc) if self.Rc else None
        rows = torch.zeros(n, self.R, dtype=torch.uint8, device=self.device)
        crow = torch.zeros(n, max(self.Rc, 1), dtype=self.count_dtype, device=self.device)
        for k, s in enumerate(self.pool_scales):
            o, Hs, Ws, Hp, Wp = self.geom[s]
            pool = pool_from_scratch(known, visited, s).round().int()
            full = self.tmpl_counts[o: o + 3 * Hp * Wp].view(3, Hp, Wp).expand(n, 3, Hp, Wp).clone()
            full[:, :, half: half + Hs, half: half + Ws] += pool
            crow[:, o: o + 3 * Hp * Wp] = full.reshape(n, -1)
            lut_i = torch.minimum(full.long().clamp(min=0), self.lut_max[k]) + self.lut_off[k]
            rows[:, o: o + 3 * Hp * Wp] = self.lut[lut_i].reshape(n, -1)
        code = torch.where(visited, VISITED, known.long())
        pad = torch.full((n, H + 2, W + 2), OBSTACLE, dtype=torch.long, device=self.device)
        pad[:, 1:-1, 1:-1] = code
        kp = self.kpad.view(-1, H + 4, W + 4)
        kp[idx] = OBSTACLE
        kp[idx, 1:-1, 1:-1] = pad.to(torch.int8)
        unk = pad == UNKNOWN
        nb_unk = unk[:, :-2, 1:-1] | unk[:, 2:, 1:-1] | unk[:, 1:-1, :-2] | unk[:, 1:-1, 2:]
        p1 = self.tmpl_bytes[self.Rc:].view(self.Hp1, self.Wp1).expand(n, self.Hp1, self.Wp1).clone()
        p1[:, half: half + H, half: half + W] = (code + 4 * nb_unk.long()).to(torch.uint8)
        rows[:, self.Rc:] = p1.reshape(n, -1)
        seg[idx] = rows
        if cnts is not None:
            cnts[idx] = crow

    def pools(self) -> dict:
        """The pooled block counts ``{s: float [B, 3, ceil(H/s), ceil(W/s)]}`` (scales > 1), as
        :func:`pool_from_scratch` computes them (for tests)."""
        out = {}
        B, half = self.world.B, self.half
        for s in self.pool_scales:
            if s == 1:
                continue
            o, Hs, Ws, Hp, Wp = self.geom[s]
            full = self.counts.view(B, self.Rc)[:, o: o + 3 * Hp * Wp].view(B, 3, Hp, Wp)
            tmpl = self.tmpl_counts[o: o + 3 * Hp * Wp].view(3, Hp, Wp)
            out[s] = (full - tmpl)[:, :, half: half + Hs, half: half + Ws].float()
        return out

    # ------------------------------------------------------------------------------------------
    # the observation
    # ------------------------------------------------------------------------------------------

    def observe(self, guide_moves: Optional[torch.Tensor] = None, out: Optional[torch.Tensor] = None,
                home: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The uint8 observation ``[B, C, L, L]`` of the current state (written into ``out`` if given);
        ``home`` is the ``home_distance`` fraction ``[B]`` (with ``obs_home``)."""
        w = self.world
        if self.fused and (out is None or out.is_contiguous()):  # one compiled pass (kernels.observe)
            if out is None:
                out = torch.empty(w.B, self.n_channels, self.L, self.L, dtype=torch.uint8)
            kernels.observe(self, home if self.obs_home else None, guide_moves, out)
            return out
        if w.small_batch:  # row starts and single pixels in plain Python (World.PYTHON_MAX_BATCH)
            return self._observe_small(guide_moves, out, home)
        return self._observe_batched(guide_moves, out, home)

    def _py(self) -> dict:
        """Python-list copies of the lookup tables :meth:`_observe_small` reads (built once)."""
        if self._py_tables is None:
            self._py_tables = dict(
                pos_lut=self._pos_lut.tolist(), group=self._group.tolist(), chan_px=self._chan_px.tolist(),
                ov=list(zip(self._ov_a.tolist(), self._ov_b.tolist(), self._ov_h.tolist())),
                guide_px=self._guide_px.tolist() if self.guide_channel is not None else None)
        return self._py_tables

    def _observe_small(self, guide_moves, out, home) -> torch.Tensor:
        """:meth:`_observe_batched` for a few robots on the CPU: the same bytes, the row starts and
        the single pixels computed in Python from the same lookup tables and the same float ops."""
        w = self.world
        B, L, C, W = w.B, self.L, self.n_channels, w.W
        t = self._py()
        pos, base = w.pos.tolist(), w.base.tolist()
        battery = _to_byte(w.battery()).tolist()
        frac = _to_byte((w.steps.float() / w.max_steps.clamp(min=1).float()).clamp(0, 1)).tolist()
        homes = _to_byte(home).tolist() if self.obs_home else None
        nc = 1 + len(self.centred)
        T, px, vals = [], [], []
        moves = guide_moves.tolist() if (self.guide_channel is not None and guide_moves is not None) else None
        for b in range(B):
            rb = b * self.R
            at = t["pos_lut"][pos[b][0] * W + pos[b][1]]
            row = [0, battery[b] * L, frac[b] * L, rb + at[0], rb] + [rb + x for x in at[1:nc]]
            if homes is not None:
                row.append(homes[b] * L)
            T.append(row)
            bt = t["pos_lut"][base[b][0] * W + base[b][1]]
            ob = b * self._obs_stride
            for k, (ca, cb, ch) in enumerate(t["ov"]):
                i = ca * bt[nc + 2 * k] + cb * at[nc + 2 * k] + ch
                j = ca * bt[nc + 2 * k + 1] + cb * at[nc + 2 * k + 1] + ch
                vals.append(255 if (0 <= i < L and 0 <= j < L) else 0)
                px.append(min(max(i, 0), L - 1) * L + min(max(j, 0), L - 1) + t["chan_px"][k] + ob)
            if moves is not None:
                g0 = ob + self.guide_channel * L * L
                px += [g0 + p for p in t["guide_px"]]
                vals += [255 if m else 0 for m in moves[b]]
        if out is None:
            out = torch.empty(B, C, L, L, dtype=torch.uint8, device=self.device)
        self._gather(torch.tensor(T), out)
        if px:
            out.view(-1).put_(torch.tensor(px), torch.tensor(vals, dtype=torch.uint8))
        return out

    def _gather(self, T: torch.Tensor, out: torch.Tensor) -> None:
        """Every row of the observation from the rendered buffer (row starts ``T[b, group[c]] +
        const_roff[c, i]``), then the ``s1`` key rows expanded."""
        B, C, L = out.shape[0], self.n_channels, self.L
        starts = T.index_select(1, self._group)[:, :, None] + self._const_roff  # [B, C, L]
        torch.index_select(self.rows, 0, starts.view(-1), out=out.view(B * C * L, L))
        self._expand_s1(out)

    def _expand_s1(self, out: torch.Tensor) -> None:
        """The key rows gathered into the ``s1`` free channel, expanded to its 4 planes in place."""
        if self._s1_channel is not None:
            B, L = out.shape[0], self.L
            c1 = self._s1_channel
            key = out[:, c1].int().view(-1)
            for p, ch in zip((1, 2, 3, 0), (c1 + 1, c1 + 2, c1 + 4, c1)):
                out[:, ch].copy_(torch.index_select(self._key_planes[p], 0, key).view(B, L, L))

    def _observe_batched(self, guide_moves, out, home) -> torch.Tensor:
        w = self.world
        B, L, C = w.B, self.L, self.n_channels
        pos = w.pos
        r, c = pos[:, 0], pos[:, 1]
        battery = _to_byte(w.battery()).long()
        frac = _to_byte((w.steps.float() / w.max_steps.clamp(min=1).float()).clamp(0, 1)).long()
        # Row start of every source group: zero row, battery, step fraction, s1, global, centred scales;
        # the position-dependent parts and the overlays' blocks come from one per-cell lookup.
        rb = self._robot_base[:, None]
        at_pos = self._pos_lut.index_select(0, r * w.W + c)  # [B, 1 + S + 2 * O]
        nc = 1 + len(self.centred)
        T = torch.cat([torch.zeros_like(rb), (battery * L)[:, None], (frac * L)[:, None], rb + at_pos[:, :1], rb,
                       rb + at_pos[:, 1:nc]] + ([(_to_byte(home).long() * L)[:, None]] if self.obs_home else []), 1)
        if out is None:
            out = torch.empty(B, C, L, L, dtype=torch.uint8, device=self.device)
        self._gather(T, out)
        # Single pixels, all overlays at once: the base (every view), the robot (global view), the guide.
        flat = out.view(-1)
        if self._overlays:
            O = len(self._overlays)
            rc = at_pos[:, nc:].view(B, O, 2)  # (row, col) // s of the robot, per overlay
            bc = self._pos_lut.index_select(0, w.base[:, 0] * w.W + w.base[:, 1])[:, nc:].view(B, O, 2)
            ij = self._ov_a[:, None] * bc + self._ov_b[:, None] * rc + self._ov_h[:, None]
            ok = ((ij >= 0) & (ij < L)).all(-1)
            ij = ij.clamp_(0, L - 1)
            at = ij[..., 0] * L + ij[..., 1] + self._chan_px + self._obs_base[:, None]
            flat.put_(at, ok.to(torch.uint8) * 255)
        if self.guide_channel is not None and guide_moves is not None:
            at = self._obs_base[:, None] + self.guide_channel * L * L + self._guide_px
            flat.put_(at, guide_moves.to(torch.uint8) * 255)
        return out
