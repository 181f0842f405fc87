"""The guide: the moves that start a shortest known path to the nearest target, and its length.

A *target* is an unknown cell or a known-free cell not yet visited; paths pass through every cell not
known to be an obstacle. The guide reads only what the robot knows, never the true map. It feeds the
``guide`` observation channel and the guide-shaping reward (:func:`permqn.rewards.reward_terms`).
The search is :func:`permqn.planning.nearest_target_moves`: grown in a window around each robot and
widened only for the robots still undecided, so a robot whose target is near costs a constant.
"""

from __future__ import annotations

from typing import Sequence

import torch

from permqn.planning import DEFAULT_RADII, nearest_target_moves


class Guide:
    """Guide moves and distances of a :class:`permqn.world.core.World`'s robots.

    Args:
        world: the world.
        radii: window radii tried before the whole grid (see :func:`nearest_target_moves`).
    """

    def __init__(self, world, radii: Sequence[int] = DEFAULT_RADII):
        self.world = world
        self.radii = tuple(radii)

    def __call__(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(moves, dist)``: bool ``[B, 4]`` in action order and long ``[B]`` (0 when nothing is left)."""
        w = self.world
        return nearest_target_moves(w.known, w.pos, w.visited, radii=self.radii)
