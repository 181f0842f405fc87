"""Bases and coverable masks for a batch of maps: connected components labelled in one call.

A base is a seeded uniformly random cell of the map's largest 4-connected free component (or the
fixed ``start``), and the coverable mask is the component holding the base (docs/spec.md#world; the
single-map versions are :func:`permqn.common.maps.pick_start` and :func:`permqn.common.maps.coverable_mask`, which
this reproduces draw for draw). New maps of a reset (generated ones) go through the fused
union-find of :func:`permqn.world.kernels.label_cover`, split over ``torch.get_num_threads()`` threads,
which finds each map's component and its size in one pass; without numba, all maps of a reset are
labelled by one ``scipy.ndimage.label`` call over ``[n, H, W]`` with an in-plane structure (no
connection between maps). Maps that come back (a fixed map, reset every episode) are labelled once
with scipy and cached by their content. Both give the same components, bases and masks (tested).
"""

from __future__ import annotations

import hashlib
from typing import Optional

import numpy as np
import torch
from scipy import ndimage

from permqn.common.errors import InputError
from permqn.world import kernels

#: 4-connectivity within each map of a ``[n, H, W]`` stack, none across maps.
_STRUCTURE = np.zeros((3, 3, 3), dtype=bool)
_STRUCTURE[1] = ndimage.generate_binary_structure(2, 1)


class _Labelled:
    """One map's labels with its largest component (label and row-major flat cells)."""

    __slots__ = ("labels", "largest", "cells")

    def __init__(self, labels: np.ndarray, largest: int, cells: Optional[np.ndarray]):
        self.labels, self.largest, self.cells = labels, largest, cells


def label_maps(obstacle: np.ndarray) -> tuple[list[_Labelled], np.ndarray]:
    """Label the free components of every map of ``obstacle`` ``[n, H, W]`` (bool) at once; also
    returns the ``[n, H, W]`` label array (map ``j``'s labels are ``labels[j]``)."""
    n = obstacle.shape[0]
    labels, _ = ndimage.label(~obstacle, structure=_STRUCTURE)
    # Labels are numbered in scan order, so map j owns the contiguous range (max of earlier maps, max_j].
    # Per map, a bincount of its own labels stays in cache (one over the whole stack would not).
    out = []
    lo = 1
    for j in range(n):
        lab = labels[j]
        hi = int(lab.max())
        if hi < lo:
            out.append(_Labelled(lab, 0, None))
            continue
        # Obstacles (label 0) go to bin 0 with the offset; this map has no labels in 1 .. lo - 1.
        sizes = np.bincount(np.maximum(lab.ravel() - (lo - 1), 0))
        sizes[0] = 0
        # argmax takes the first maximum: on a tie the component met first in row-major order wins.
        out.append(_Labelled(lab, int(lo - 1 + np.argmax(sizes)), None))
        lo = hi + 1
    return out, labels


class ComponentCache:
    """Draws bases and coverable masks; caches the labels of maps seen before (when asked to)."""

    def __init__(self, max_entries: int = 64):
        self.max_entries = max_entries
        self._cache: dict[bytes, _Labelled] = {}

    def _labelled(self, grids: np.ndarray, cache: bool) -> tuple[list[_Labelled], Optional[np.ndarray]]:
        if not cache:
            return label_maps(grids)
        keys = [hashlib.blake2b(g.tobytes(), digest_size=16).digest() for g in grids]
        missing = {}
        for j, k in enumerate(keys):
            if k not in self._cache and k not in missing:
                missing[k] = j
        if missing:
            for k, lab in zip(missing, label_maps(grids[list(missing.values())])[0]):
                if len(self._cache) >= self.max_entries:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[k] = lab
        return [self._cache[k] for k in keys], None

    def bases_and_coverable(self, grids: torch.Tensor, start: Optional[tuple[int, int]],
                            rng: np.random.Generator, map_name: str, cache: bool = False,
                            labelled: Optional["ChunkLabeller"] = None
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bases (long ``[n, 2]``), coverable masks (bool ``[n, H, W]``) and their cell counts (long
        ``[n]``) of the maps ``grids``.

        Bases are drawn with one ``rng.integers`` call per map, in order (as :func:`pick_start`).
        ``labelled`` holds the components of new maps already labelled while they were drawn."""
        g = grids.cpu().numpy().astype(bool, copy=False)
        n, H, W = g.shape
        if labelled is not None or (not cache and kernels.AVAILABLE):
            return self._fused(g, start, rng, map_name, labelled)
        labelled, full = self._labelled(g, cache)
        bases = np.empty((n, 2), dtype=np.int64)
        if start is not None:
            if g[:, start[0], start[1]].any():
                raise InputError(map_name, f"start {start} is on an obstacle")
            bases[:] = start
            cover_label = np.array([lab.labels[start] for lab in labelled], dtype=np.int64)
        else:
            if any(lab.largest == 0 for lab in labelled):
                raise ValueError("the map has no free cell")
            cover_label = np.array([lab.largest for lab in labelled], dtype=np.int64)
        if full is not None:
            cover = full == cover_label[:, None, None]
        elif all(lab is labelled[0] for lab in labelled):
            cover = labelled[0].labels[None] == cover_label[:, None, None]
        else:
            cover = np.stack([lab.labels for lab in labelled]) == cover_label[:, None, None]
        if start is None:
            # One draw per map, in order, among the largest component's cells in row-major order.
            flat_cover = cover.reshape(n, -1)
            for j, lab in enumerate(labelled):
                if cache:
                    if lab.cells is None:
                        lab.cells = np.flatnonzero(flat_cover[j])
                    cells = lab.cells
                else:
                    cells = np.flatnonzero(flat_cover[j])
                bases[j] = divmod(int(cells[int(rng.integers(len(cells)))]), W)
        cover_t = torch.from_numpy(np.ascontiguousarray(cover))
        n_free = cover_t.view(torch.uint8).flatten(1).sum(1, dtype=torch.int32).long()  # (a bool sum is 2x slower)
        return torch.from_numpy(bases), cover_t, n_free

    @staticmethod
    def _fused(g: np.ndarray, start, rng: np.random.Generator, map_name: str, labelled=None):
        """:meth:`bases_and_coverable` of new maps through :func:`permqn.world.kernels.label_cover`."""
        n, H, W = g.shape
        if start is not None and g[:, start[0], start[1]].any():
            if labelled is not None:
                labelled.close()
            raise InputError(map_name, f"start {start} is on an obstacle")
        if labelled is not None:
            cover, n_free = labelled.result(g)  # (after the start check: result() also ends its threads)
        else:
            cover, n_free = kernels.label_cover(g, _first_cells(start, n, W), threads=torch.get_num_threads())
        if start is not None:
            bases = np.tile(np.asarray(start, dtype=np.int64), (n, 1))
        else:
            if (n_free == 0).any():
                raise ValueError("the map has no free cell")
            # one draw per map, in order, among the component's cells in row-major order (as pick_start)
            ks = np.array([rng.integers(int(k)) for k in n_free], dtype=np.int64)
            flat = kernels.kth_cells(cover, ks, threads=torch.get_num_threads())
            bases = np.stack([flat // W, flat % W], 1)
        return torch.from_numpy(bases), torch.from_numpy(cover), torch.from_numpy(n_free)


def _first_cells(start: Optional[tuple[int, int]], n: int, W: int) -> np.ndarray:
    """The ``start`` argument of :func:`permqn.world.kernels.label_cover`: the flat start, or -1."""
    return np.full(n, -1 if start is None else start[0] * W + start[1], dtype=np.int64)


class ChunkLabeller:
    """Labels new maps chunk by chunk in worker threads while the next chunks are drawn.

    Passed as ``on_chunk`` to :meth:`permqn.common.maps.RandomMaps.sample_with_inside` (by the env, for a
    reset of more than one chunk of cells with more than one torch thread): each chunk is
    labelled by :func:`permqn.world.kernels.label_cover` in a pool of ``threads - 1`` threads (the
    drawing thread is the other one, and labels the chunks still waiting once the draw is done), so
    the float64 draw of the cells and the labelling overlap. A
    map that came out all obstacle gets a fallback cell after the chunks: :meth:`result` labels
    such maps again (the kernel reads each cell once, so its first labelling saw either no free
    cell, n_free 0, or already the fallback cell, which is right).
    """

    def __init__(self, n: int, H: int, W: int, start: Optional[tuple[int, int]], threads: int):
        from concurrent.futures import ThreadPoolExecutor

        self.H, self.W = H, W
        self.cover = np.empty((n, H * W), dtype=bool)
        self.n_free = np.empty(n, dtype=np.int64)
        self.first = _first_cells(start, n, W)
        self.pool = ThreadPoolExecutor(max(1, threads - 1)) if threads > 1 else None
        self.futures: list = []

    def __call__(self, i: int, j: int, part: torch.Tensor) -> None:
        g = part.numpy().reshape(j - i, -1)
        if self.pool is None:
            self._label(i, j, g)
        else:
            self.futures.append((self.pool.submit(self._label, i, j, g), (i, j, g)))

    def _label(self, i: int, j: int, g: np.ndarray) -> None:
        kernels.label_flat(g, self.H, self.W, self.first[i:j], self.cover[i:j], self.n_free[i:j])

    def close(self) -> None:
        """Wait for the chunks handed out and end the threads (idempotent)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def result(self, grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(cover [n, H, W], n_free [n])`` of the final maps ``grids``, once every chunk is done."""
        try:
            # the drawing thread is free now: it labels the chunks no worker has started, from the
            # last one back, while the workers finish theirs from the front
            for f, chunk in reversed(self.futures):
                if f.cancel():
                    self._label(*chunk)
            for f, _ in self.futures:
                if not f.cancelled():
                    f.result()
        finally:
            self.close()
        redo = np.flatnonzero(self.n_free == 0)
        if redo.size:
            cover, n_free = kernels.label_cover(grids[redo], self.first[redo])
            self.cover[redo] = cover.reshape(redo.size, -1)
            self.n_free[redo] = n_free
        return self.cover.reshape(-1, self.H, self.W), self.n_free
