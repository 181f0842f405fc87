"""The guide: the moves that start a shortest known path to the nearest target, and its length.

A *target* is an unknown cell or a known-free cell not yet visited; paths pass through every cell not
known to be an obstacle. The guide reads only what the robot knows, never the true map. It feeds the
``guide`` observation channel and the guide-shaping reward (:func:`permqn.paper.rewards.reward_terms`).
The search is :func:`permqn.world.search.nearest_target_moves`: grown in a window around each robot and
widened only for the robots still undecided, so a robot whose target is near costs a constant. On
the CPU the same answer comes from one compiled breadth-first search per robot
(:func:`permqn.world.kernels.nearest_moves`), which stops at the nearest target's layer.
"""

from __future__ import annotations

from typing import Sequence

import torch

from permqn.world.search import DEFAULT_RADII, first_moves, nearest_target_moves
from permqn.world import kernels
from permqn.world.cells import FREE, VISITED


class Guide:
    """Guide moves and distances of a :class:`permqn.world.core.World`'s robots.

    Args:
        world: the world.
        radii: window radii tried before the whole grid (see :func:`nearest_target_moves`).
    """

    def __init__(self, world, radii: Sequence[int] = DEFAULT_RADII):
        self.world = world
        self.radii = tuple(radii)
        self.fused = kernels.on(world.device)

    def __call__(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(moves, dist)``: bool ``[B, 4]`` in action order and long ``[B]`` (0 when nothing is left)."""
        w = self.world
        if self.fused:  # one exact breadth-first search per robot, compiled (permqn.world.kernels)
            return kernels.nearest_moves(w.known, w.visited, w.pos)
        # A small CPU batch (World.small_batch) searches each robot in plain Python first
        # (permqn.world.search.first_moves): a few cells for a near target; a far one falls back to the wavefront.
        if w.small_batch:
            return self._small_batch()
        return nearest_target_moves(w.known, w.pos, w.visited, radii=self.radii)

    def _small_batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.world
        H, W = w.H, w.W
        # From known and visited (not the World.codes mirror): the guide reads the world's tensors
        # directly, with passable_and_target's rule (a visited cell is no target unless unknown).
        codes = torch.where(w.visited & (w.known == FREE), VISITED, w.known).to(torch.int8).numpy()
        masks, dists, far = [], [], []
        for b, (r, c) in enumerate(w.pos.tolist()):
            found = first_moves(codes[b].tobytes(), H, W, r * W + c)
            if found is None:
                far.append(b)
                found = (0, 0)
            masks.append(found[0])
            dists.append(found[1])
        moves = torch.tensor([[bool(m >> a & 1) for a in range(4)] for m in masks], dtype=torch.bool)
        dist = torch.tensor(dists, dtype=torch.long)
        if far:
            idx = torch.tensor(far)
            moves[idx], dist[idx] = nearest_target_moves(w.known[idx], w.pos[idx], w.visited[idx], radii=self.radii)
        return moves, dist
