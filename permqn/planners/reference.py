"""The known-map reference: a planner that sees the whole map, the lower anchor of results tables.

An online explorer cannot know where the obstacles are before it senses them; this planner is told.
It is the frontier rule run on the *true* map: every coverable cell is known free from the start,
so the robot walks the shortest path (over true free cells) to the nearest cell it has not yet
visited, never bumps and never plans through a wall. That is a greedy offline coverage tour: not
the shortest tour (that is a travelling-salesman problem on the grid graph), but what a robot with
a perfect map and a nearest-first rule achieves, and so the target an online agent approaches when
it has learned what the map is likely to hide (issue 9).

It is privileged: it reads ``env.true_map``, which no other policy may. It is reported beside the
policies in every table as ``known-map`` and is never a competitor.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from permqn.planners.classical import FrontierPolicy, WarnsdorffPolicy
from permqn.envs.coverage import FREE, OBSTACLE, VISITED


class KnownMapPolicy(FrontierPolicy):
    """Nearest-unvisited-cell tour over the true map (privileged reference, not an online policy).

    Each step, the known map handed to the frontier rule is replaced by the true one: true
    obstacles (and everything outside the coverable component) as ``OBSTACLE``, coverable cells as
    ``FREE``, and the cells the robot has visited (read from ``"known_map"``) as ``VISITED``.

    Args:
        env: the env it acts in; its true maps and coverable masks are read at every call, so map
            changes at reset are followed.
    """

    def __init__(self, env: Any):
        super().__init__(env)
        if env is None:
            raise ValueError("KnownMapPolicy needs the env (it reads the true map)")
        self._env = env

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        known = td.get("known_map")
        shape = known.shape
        cover = self._env.coverable.to(known.device).reshape(shape)
        true_codes = torch.where(cover, FREE, OBSTACLE).to(known.dtype)
        td.set("known_map", torch.where(known == VISITED, known, true_codes))
        try:
            return super().forward(td)
        finally:
            td.set("known_map", known)


class KnownMapWarnsdorffPolicy(KnownMapPolicy):
    """The known-map tour with :class:`permqn.planners.classical.WarnsdorffPolicy`'s tie-break (fewest open
    neighbours on the true map, then the heading, then action order). Privileged like
    :class:`KnownMapPolicy`: a *teacher* for imitation (``scripts/train_imitation.py --teacher
    known-map-warnsdorff``), never a competitor. Ours (docs/research/neural.md, "Guide actions")."""

    tie_key = WarnsdorffPolicy.tie_key
