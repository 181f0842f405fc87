"""Tests for permqn.planners.reference: the known-map references (privileged lower anchors): the tour
follower (known-map) and the nearest-unvisited walk (known-map-greedy)."""

from __future__ import annotations

import numpy as np
import pytest

from permqn.planners.classical import FrontierPolicy
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.common.maps import RandomMaps
from permqn.planners.reference import KnownMapGreedyPolicy, KnownMapPolicy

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
    (ep,) = _run(KnownMapGreedyPolicy, WALL)
    assert ep["coverage"] == 1.0
    assert ep["bumps"] == 0
    # 25 free cells; a perfect tour needs 24 moves; the greedy tour revisits at most a few cells.
    assert 24 <= ep["steps"] <= 30
    # The tour follower finds a perfect one: down the left half, through the gap, up the right.
    (ep,) = _run(KnownMapPolicy, WALL)
    assert ep["coverage"] == 1.0 and ep["bumps"] == 0 and ep["steps"] == 24


@pytest.mark.parametrize("policy", [KnownMapPolicy, KnownMapGreedyPolicy])
@pytest.mark.parametrize("batch", [1, 3])
def test_known_map_tour_never_bumps_and_is_not_longer_than_frontier_on_random_maps(batch, policy):
    grids = RandomMaps(20, 20, 0.25).sample(batch, __import__("torch").Generator().manual_seed(3)).numpy()
    ref = _run(policy, grids, batch=batch, start=None)
    fro = _run(FrontierPolicy, grids, batch=batch, start=None)
    for r, f in zip(ref, fro):
        assert r["coverage"] == 1.0 and r["bumps"] == 0
        assert f["bumps"] > 0  # the online planner does bump into what it did not know
    assert sum(r["steps"] for r in ref) <= sum(f["steps"] for f in fro)


@pytest.mark.parametrize("policy", [KnownMapPolicy, KnownMapGreedyPolicy])
def test_known_map_policy_needs_the_env(policy):
    with pytest.raises(ValueError, match="needs the env"):
        policy(None)


def test_the_tour_is_shorter_than_the_greedy_walk_on_random_maps():
    grids = RandomMaps(20, 20, 0.25).sample(3, __import__("torch").Generator().manual_seed(3)).numpy()
    tour = _run(KnownMapPolicy, grids, batch=3, start=None)
    greedy = _run(KnownMapGreedyPolicy, grids, batch=3, start=None)
    assert sum(t["steps"] for t in tour) < sum(g["steps"] for g in greedy)
    assert all(t["steps"] <= g["steps"] for t, g in zip(tour, greedy))


def test_the_tour_follower_rejoins_its_walk_when_moved_off_it():
    """A wrapper that overrides the first moves (as the safe-return shield may) pushes the robot off
    the walk; the follower takes the shortest way back to the walk's next unvisited cell and still
    covers everything, without a bump."""
    from tensordict.nn import TensorDictModuleBase

    class Detour(TensorDictModuleBase):
        in_keys, out_keys = ["position"], ["action"]

        def __init__(self, policy):
            super().__init__()
            self.policy, self.calls = policy, 0

        def forward(self, td):
            td = self.policy(td)
            self.calls += 1
            if self.calls <= 3:  # right, right, down: off the tour's first moves (down the left half)
                td.set("action", __import__("torch").full_like(td.get("action"), 3 if self.calls < 3 else 1))
            return td

    env = CoverageEnv(WALL, batch_size=[1], start=(0, 0), include_known_map=True, seed=0,
                      obs_crop=3, obs_scales=(1,), obs_global=False)
    (ep,) = run_episodes(env, Detour(KnownMapPolicy(env)))[0]
    assert ep["coverage"] == 1.0 and ep["bumps"] == 0 and ep["steps"] > 24


@pytest.mark.parametrize("batch", [1, 3])
def test_known_map_warnsdorff_teacher_never_bumps_and_covers(batch):
    from permqn.planners.reference import KnownMapWarnsdorffPolicy

    grids = RandomMaps(20, 20, 0.25).sample(batch, __import__("torch").Generator().manual_seed(3)).numpy()
    for r in _run(KnownMapWarnsdorffPolicy, grids, batch=batch, start=None):
        assert r["coverage"] == 1.0 and r["bumps"] == 0
