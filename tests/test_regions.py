"""Decisions at the level of regions: the macro env (rewards, k, masks, specs), the fully
convolutional Q-network, the semi-MDP Double DQN target and a tiny training run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from permqn.envs.coverage import OBSTACLE, UNKNOWN, VISITED, CoverageEnv
from permqn.envs.regions import RegionEnv, reachable_open, region_masks
from permqn.learners.region_qnet import (CHECKPOINT_KIND, RegionQNet, RegionTrainConfig, double_dqn_target,
                                         greedy_regions, load_region_net, masked_q, train_regions)


def _grid() -> np.ndarray:
    """A 16 x 16 map with a few walls (True = obstacle)."""
    g = np.zeros((16, 16), dtype=bool)
    g[4, 2:9] = True
    g[10:14, 11] = True
    g[7, 12:15] = True
    return g


def test_check_env_specs_batched_and_unbatched():
    check_env_specs(RegionEnv(CoverageEnv(_grid(), batch_size=(3,), seed=0), region=8))
    check_env_specs(RegionEnv(CoverageEnv(_grid(), seed=1), region=5))


def test_macro_reward_is_the_sum_of_step_rewards_and_k_the_steps_walked():
    start = (0, 0)
    env = RegionEnv(CoverageEnv(_grid(), batch_size=(2,), start=start, seed=0), region=8)
    singles = [CoverageEnv(_grid(), start=start, seed=0) for _ in range(2)]
    for s in singles:
        s.reset()
    td = env.reset()
    for _ in range(3):
        mask = td["action_mask"]
        valid = [m.nonzero().reshape(-1) for m in mask]
        # the robots work on different regions, so one waits while the other walks
        td["action"] = torch.stack([valid[0][0], valid[1][-1]])
        nxt = env.step(td)["next"]
        for b in range(2):
            actions = env.last_actions[b]
            assert int(nxt["macro_steps"][b]) == len(actions) > 0
            total = 0.0
            for a in actions:
                total += float(singles[b].fast_step(torch.tensor(a))["reward"])
            assert float(nxt["reward"][b]) == pytest.approx(total, rel=1e-5, abs=1e-4)
            assert int(nxt["step_count"][b]) == int(singles[b].world.steps[0])
            assert torch.equal(singles[b].world.codes[0], env.base.world.codes[b])
        if bool(nxt["done"].any()):
            break
        td = nxt


def test_a_covered_region_is_invalid():
    grid = np.zeros((16, 16), dtype=bool)
    env = RegionEnv(CoverageEnv(grid, start=(0, 0), seed=0), region=8)
    td = env.reset()
    assert td["action_mask"].tolist() == [True] * 4
    td["action"] = torch.tensor(0)
    nxt = env.step(td)["next"]
    assert bool(env.base.world.visited[0, :8, :8].all())
    assert nxt["action_mask"].tolist() == [False, True, True, True]
    assert int(nxt["macro_steps"]) >= 63


def test_an_unreachable_region_is_invalid():
    codes = np.full((1, 16, 16), VISITED, dtype=np.int8)
    codes[0, 8:, 8:] = UNKNOWN  # region 3 is unknown but walled off by known obstacles
    codes[0, 7, 7:] = OBSTACLE
    codes[0, 7:, 7] = OBSTACLE
    codes[0, 0, 15] = UNKNOWN  # region 1 holds one open cell, reachable
    mask = region_masks(reachable_open(codes, np.array([[0, 0]])), 8)
    assert mask.tolist() == [[False, True, False, False]]
    codes[0, 7, 12] = UNKNOWN  # a gap in the wall: region 3 becomes reachable
    mask = region_masks(reachable_open(codes, np.array([[0, 0]])), 8)
    assert mask.tolist() == [[False, True, False, True]]


@pytest.mark.parametrize("shape", [(16, 16), (32, 32), (64, 48)])
def test_network_output_per_region_on_any_size(shape):
    torch.manual_seed(0)
    net = RegionQNet(region=8)
    x = torch.randint(0, 2, (2, 8, *shape), dtype=torch.uint8)
    q = net(x)
    assert q.shape == (2, (shape[0] // 8) * (shape[1] // 8))
    mask = torch.zeros_like(q, dtype=torch.bool)
    mask[:, 1] = True
    assert greedy_regions(q, mask).tolist() == [1, 1]
    assert torch.isinf(masked_q(q, mask)[:, 0]).all()
    assert not any(isinstance(m, torch.nn.Linear) for m in net.modules())


def test_double_dqn_target_discounts_by_gamma_to_the_k():
    reward = torch.tensor([1.0, 2.0, 0.5])
    k = torch.tensor([3, 1, 2])
    terminated = torch.tensor([False, True, False])
    online = torch.tensor([[1.0, 5.0, 3.0], [0.0, 0.0, 9.0], [4.0, 1.0, 0.0]])
    target = torch.tensor([[10.0, 20.0, 30.0], [1.0, 1.0, 1.0], [7.0, 8.0, 9.0]])
    mask = torch.tensor([[True, False, True], [True, True, True], [False, False, False]])
    got = double_dqn_target(reward, k, terminated, online, target, mask, gamma=0.9)
    # row 0: online argmax over the valid targets is 2 (3 > 1), the target net's value there is 30
    # row 1: terminal, no bootstrap; row 2: no valid target, no bootstrap
    assert torch.allclose(got, torch.tensor([1.0 + 0.9 ** 3 * 30.0, 2.0, 0.5]))


def test_tiny_training_run_writes_a_loadable_checkpoint(tmp_path):
    cfg = RegionTrainConfig(map_size=12, region=6, batch=2, macro_steps=6, warmup=4, batch_size=4,
                            updates_per_step=1, target_every=2, width=4, eval_every=6, eval_maps=1, eval_episodes=1)
    out = train_regions(cfg, run_dir=tmp_path, tensorboard=True)
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["kind"] == CHECKPOINT_KIND
    net = load_region_net(tmp_path / "checkpoint.pt")
    for key, value in out["net"].state_dict().items():
        assert torch.equal(net.state_dict()[key], value)
    assert 0.0 < out["eval"]["coverage"] <= 1.0
    assert any("train/loss" in row for row in out["history"])
    assert list((tmp_path / "tensorboard").rglob("events.out.tfevents.*"))


def test_large_margin_loss_by_hand():
    from permqn.learners.region_qnet import large_margin_loss

    q = torch.tensor([[1.0, 0.5, 3.0], [2.0, 0.0, 0.0], [0.0, 9.0, 0.0]])
    mask = torch.tensor([[True, True, False], [True, True, True], [True, True, True]])
    action = torch.tensor([1, 0, 0])
    demo = torch.tensor([True, True, False])
    # row 0: max(1 + 0.8, 0.5 + 0) over the valid 0, 1 (3.0 is invalid) = 1.8, minus Q(a_E) 0.5 -> 1.3
    # row 1: the demonstrated 0 leads by 2 > 0.8: max(2, 0.8, 0.8) - 2 = 0; row 2 is not a demonstration
    got = large_margin_loss(q, mask, action, demo, margin=0.8)
    assert torch.isclose(got, torch.tensor((1.3 + 0.0) / 2))
    assert float(large_margin_loss(q, mask, action, torch.zeros(3, dtype=torch.bool), 0.8)) == 0.0


def test_demonstrations_warm_start_the_net_towards_the_rule(tmp_path):
    """A run with demonstrations of the nearest-region rule and pretraining updates on them trains,
    evaluates and records its warm-start settings in the checkpoint."""
    cfg = RegionTrainConfig(map_size=12, region=6, batch=2, macro_steps=4, warmup=4, batch_size=8,
                            updates_per_step=1, target_every=2, width=4, eval_every=4, eval_maps=1, eval_episodes=1,
                            demo_macro_steps=6, pretrain_updates=20)
    out = train_regions(cfg, run_dir=tmp_path, tensorboard=False)
    assert out["checkpoint"]["config"]["demo_macro_steps"] == 6
    assert 0.0 < out["eval"]["coverage"] <= 1.0 and any("train/loss" in row for row in out["history"])
