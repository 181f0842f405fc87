"""The privileged rollout choice of region and the cost regression (permqn.learners.region_rollout)."""

import numpy as np
import pytest
import torch

from permqn.common.maps import RandomMaps
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.planners import make_baseline
from permqn.world import kernels
from permqn.world.search import distance_field

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed (or PERMQN_FUSED=0)")


def test_distance_field_on_a_hand_made_map():
    passable = torch.tensor([[1, 1, 1],
                             [0, 0, 1],
                             [1, 1, 1]], dtype=torch.bool)[None]
    d = distance_field(passable, torch.tensor([[0, 0]]))[0]
    assert d.tolist() == [[0, 1, 2], [-1, -1, 3], [6, 5, 4]]


@pytest.mark.parametrize("seed,style", [(0, "iid"), (1, "iid"), (2, "rooms")])
def test_rollout_choice_never_walks_more_than_warnsdorff(seed, style):
    """The rollout over the nearest-region rule simulates exactly what is then walked, so every
    robot's episode is at most as long as warnsdorff's from the same base (cost improvement)."""
    from permqn.learners.region_rollout import RolloutRegionStepPolicy

    grid = RandomMaps(20, 20, 0.15, style=style).sample(1, torch.Generator().manual_seed(seed))[0]
    steps = {}
    for name in ("warnsdorff", "rollout"):
        env = CoverageEnv(grid, batch_size=(3,), seed=seed, budget_factor=3.0, include_known_map=True)
        policy = make_baseline(name, env) if name == "warnsdorff" else RolloutRegionStepPolicy(env, region=8)
        finals, _ = run_episodes(env, policy)
        assert all(f["coverage"] == 1.0 for f in finals)
        steps[name] = [int(f["steps"]) for f in finals]
    assert all(r <= w for r, w in zip(steps["rollout"], steps["warnsdorff"])), steps


@pytest.mark.parametrize("batch", [1, 2])
def test_recorded_decisions_give_centred_cost_targets(batch):
    from permqn.learners.region_qnet import RegionQNet
    from permqn.learners.region_rollout import RolloutRegionStepPolicy, cost_dataset, decision_gain

    grid = RandomMaps(16, 16, 0.15).sample(1, torch.Generator().manual_seed(3))[0]
    env = CoverageEnv(grid, batch_size=(batch,), seed=3, budget_factor=3.0, include_known_map=True)
    policy = RolloutRegionStepPolicy(env, region=8, record=True, follow_nearest=True)
    finals, _ = run_episodes(env, policy)
    warn_env = CoverageEnv(grid, batch_size=(batch,), seed=3, budget_factor=3.0, include_known_map=True)
    warn, _ = run_episodes(warn_env, make_baseline("warnsdorff", warn_env))
    assert [f["steps"] for f in finals] == [f["steps"] for f in warn]  # it only labels
    data = cost_dataset(policy.records)
    n = len(policy.records)
    assert n > 0 and data["x"].shape == (n, 9, 16, 16) and data["y"].shape == (n, 4)
    assert torch.all(data["y"].gather(1, data["nearest"][:, None]) == 0)  # centred on the nearest region
    assert torch.all(data["y"][~data["mask"]] == 0)
    for r, y in zip(policy.records, data["y"]):
        near = r["cost"][r["regions"] == r["nearest"]]
        assert torch.allclose(y[r["regions"]], (r["cost"] - near).float() / 10)
    gain = decision_gain(RegionQNet(in_channels=9, width=4, region=8), data)
    oracle = -(data["y"].masked_fill(~data["mask"], float("inf")).min(1).values * 10).mean()
    assert gain["oracle_gain"] == pytest.approx(float(oracle)) and gain["oracle_gain"] >= 0
    assert gain["gain_margin_0"] <= gain["oracle_gain"] + 1e-6
