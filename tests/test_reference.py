"""Tests for permqn.planners.reference: the known-map reference tour (privileged lower anchor)."""

from __future__ import annotations

import numpy as np
import pytest

from permqn.planners.classical import FrontierPolicy
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.common.maps import RandomMaps
from permqn.planners.reference import KnownMapPolicy

# The base is the top-left corner; the only way to the right half is the gap at the bottom, so
# an online explorer probes the wall column from the left side, which the reference never does.
WALL = np.array([[ch == "@" for ch in row] for row in [
    "...@...",
    "...@...",
    "...@...",
    ".......",
]])


def _run(policy_cls, grid, batch=1, start=(0, 0)):
    env = CoverageEnv(grid, batch_size=[batch], start=start, include_known_map=True, seed=0,
                      obs_crop=3, obs_scales=(1,), obs_global=False)
    return run_episodes(env, policy_cls(env))[0]


def test_known_map_tour_covers_without_bumps_and_walks_a_shortest_sweep():
    (ep,) = _run(KnownMapPolicy, WALL)
    assert ep["coverage"] == 1.0
    assert ep["bumps"] == 0
    # 25 free cells; a perfect tour needs 24 moves; the greedy tour revisits at most a few cells.
    assert 24 <= ep["steps"] <= 30


@pytest.mark.parametrize("batch", [1, 3])
def test_known_map_tour_never_bumps_and_is_not_longer_than_frontier_on_random_maps(batch):
    grids = RandomMaps(20, 20, 0.25).sample(batch, __import__("torch").Generator().manual_seed(3)).numpy()
    ref = _run(KnownMapPolicy, grids, batch=batch, start=None)
    fro = _run(FrontierPolicy, grids, batch=batch, start=None)
    for r, f in zip(ref, fro):
        assert r["coverage"] == 1.0 and r["bumps"] == 0
        assert f["bumps"] > 0  # the online planner does bump into what it did not know
    assert sum(r["steps"] for r in ref) <= sum(f["steps"] for f in fro)


def test_known_map_policy_needs_the_env():
    with pytest.raises(ValueError, match="needs the env"):
        KnownMapPolicy(None)


@pytest.mark.parametrize("batch", [1, 3])
def test_known_map_warnsdorff_teacher_never_bumps_and_covers(batch):
    from permqn.planners.reference import KnownMapWarnsdorffPolicy

    grids = RandomMaps(20, 20, 0.25).sample(batch, __import__("torch").Generator().manual_seed(3)).numpy()
    for r in _run(KnownMapWarnsdorffPolicy, grids, batch=batch, start=None):
        assert r["coverage"] == 1.0 and r["bumps"] == 0
