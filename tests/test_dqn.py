"""permqn.learners.dqn: the Q-network, one DQN update, replay priorities and buffers, policy modules."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from permqn.learners import dqn
from permqn.common.config import ReplayConfig, load_config
from permqn.envs.coverage import CoverageEnv

torch.set_num_threads(1)


def _cfg(*overrides):
    return load_config(None, ["mode=dqn", "dqn.channels=[8, 16]", "dqn.hidden=32", "env.obs_crop=5",
                              "env.obs_scales=[1, 3]", *overrides])


def _env(cfg, size=8, batch=4, seed=0):
    kw = dqn.env_obs_kwargs(cfg)
    kw["obs_scales"] = tuple(kw["obs_scales"])
    return CoverageEnv(np.zeros((size, size), dtype=bool), batch_size=[batch], seed=seed, **kw)


@pytest.mark.parametrize("size", [6, 64])
def test_qnetwork_is_map_size_independent(size):
    cfg = _cfg()
    net = dqn.make_qnet(cfg, _env(cfg, 8).n_channels)
    obs = _env(cfg, size).reset()["observation"]
    assert net(obs).shape == (4, 4)
    assert net(obs[0]).shape == (4,)  # unbatched too


def _fixed_batch(cfg, env, n=64):
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.modules import EGreedyModule

    torch.manual_seed(0)
    learner = dqn.build_learner(cfg, env)
    eg = EGreedyModule(env.full_action_spec_unbatched["action"], 1.0, 1.0, 10)  # random actions
    col = Collector(env, TensorDictSequential(dqn.make_actor(learner.qnet, env), eg), frames_per_batch=n,
                    total_frames=n, auto_register_policy_transforms=False)
    data = next(iter(col))
    col.shutdown()
    return learner, data.select(*dqn.TRANSITION_KEYS).reshape(-1)


@pytest.mark.parametrize("double_dqn", [True, False])
@pytest.mark.parametrize("loss", ["l2", "smooth_l1"])
def test_one_update_lowers_the_loss_on_a_fixed_batch(double_dqn, loss):
    cfg = _cfg(f"dqn.double_dqn={str(double_dqn).lower()}", f"dqn.loss={loss}", "dqn.lr=0.001")
    env = _env(cfg)
    learner, batch = _fixed_batch(cfg, env)
    before = float(learner.loss(batch.clone())["loss"].detach())
    out = learner_out = dqn.learner_update(learner, batch.clone())
    after = float(learner.loss(batch.clone())["loss"].detach())
    assert out["loss"] == pytest.approx(before, rel=1e-5)
    assert after < before
    assert np.isfinite(learner_out["grad_norm"])


def test_update_writes_td_error_and_moves_the_target_softly():
    cfg = _cfg("dqn.tau=0.5")
    env = _env(cfg)
    learner, batch = _fixed_batch(cfg, env, n=32)
    target0 = learner.loss.target_value_network_params.clone()
    b = batch.clone()
    dqn.learner_update(learner, b)
    assert b["td_error"].shape[0] == 32
    online = learner.loss.value_network_params
    target1 = learner.loss.target_value_network_params
    # soft update: target <- 0.5 * target + 0.5 * online (after the step)
    for key in target1.keys(True, True):
        expect = 0.5 * target0[key] + 0.5 * online[key].detach()
        torch.testing.assert_close(target1[key], expect)


def test_transition_priorities_match_eq11_by_hand():
    # one env, three steps; rewards 1, 2, 3, the episode ends at the last step
    data = TensorDict({"next": {
        "reward": torch.tensor([[[1.0], [2.0], [3.0]]]),
        "done": torch.tensor([[[False], [False], [True]]]),
        "n_visited": torch.tensor([[[2], [3], [4]]]),
        "path_length": torch.tensor([[[1], [2], [3]]]),
        "step_count": torch.tensor([[[1], [2], [3]]]),
    }}, batch_size=[1, 3])
    rc = ReplayConfig(n_step=2, gamma=0.5, time_decay=0.5, epsilon=0.01)
    p = dqn.transition_priorities(data, rc)
    # R_multi (2 rewards, gamma 0.5): 1 + 0.5*2 = 2; 2 + 0.5*3 = 3.5; 3 (cut at the end)
    # P = (n_visited / path_length + R) * 0.5**step_count + 0.01
    # P0 = (2/1 + 2) * 0.5 + 0.01 = 2.01; P1 = (1.5 + 3.5) * 0.25 + 0.01 = 1.26
    # P2 = (4/3 + 3) * 0.125 + 0.01 = 0.551667
    torch.testing.assert_close(p, torch.tensor([[2.01, 1.26, 0.5516667]]))


@pytest.mark.parametrize("sampler", ["perm", "td", "uniform"])
def test_replay_buffers_store_and_sample(sampler):
    cfg = _cfg(f"replay.sampler={sampler}", "replay.capacity=100", "replay.batch_size=8")
    env = _env(cfg)
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy

    col = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=40, total_frames=40,
                    auto_register_policy_transforms=False)
    data = next(iter(col))
    col.shutdown()
    rb, kind = dqn.make_replay_buffer(cfg.replay, seed=0)
    assert kind.startswith(sampler)
    rb.extend(dqn.transitions(data, cfg.replay, kind))
    assert len(rb) == 40
    batch = rb.sample()
    assert batch["observation"].shape == (8, env.n_channels, 5, 5)
    if kind == "perm":
        # stored priorities are Eq 11's (clipped at epsilon)
        want = dqn.transition_priorities(data, cfg.replay).reshape(-1).clamp_min(cfg.replay.epsilon)
        torch.testing.assert_close(rb._sampler.priorities().float(), want.float(), rtol=1e-5, atol=1e-6)


def test_stagnation_epsilon():
    b = 64
    td = TensorDict({"action": torch.zeros(b, dtype=torch.long), "state": torch.zeros(b, dtype=torch.long),
                     "new_cell": torch.zeros(b, 1, dtype=torch.bool),
                     "step_count": torch.ones(b, 1, dtype=torch.long)}, [b])
    off = dqn.StagnationEpsilon(b, 0.0, window=3)
    on = dqn.StagnationEpsilon(b, 1.0, window=3, repeat_limit=10)
    changed = []
    for _ in range(4):
        assert (off(td.clone())["action"] == 0).all()  # eps 0: pass-through
        changed.append(bool((on(td.clone())["action"] != 0).any()))
    # no new cell for 3 steps -> stagnating from the 3rd call: before, actions are untouched
    assert changed[:2] == [False, False]
    assert changed[3]


def test_export_drops_training_state(tmp_path):
    ckpt = {"kind": "dqn", "qnet": {"w": torch.ones(2)}, "optimizer": {"state": {}}, "loss": {"a": torch.ones(1)}}
    torch.save(ckpt, tmp_path / "c.pt")
    slim = dqn.export_checkpoint(tmp_path / "c.pt", tmp_path / "s.pt")
    assert set(slim) == {"kind", "qnet"}
    assert set(torch.load(tmp_path / "s.pt", weights_only=True)) == {"kind", "qnet"}


def test_stagnation_epsilon_random_moves_skip_known_obstacles():
    # 5x5 obstacle plane (channel 0): up and left of the centre are known obstacles.
    b = 200
    obs = torch.zeros(b, 1, 5, 5, dtype=torch.uint8)
    obs[:, 0, 1, 2] = 255  # up
    obs[:, 0, 2, 1] = 255  # left
    td = TensorDict({"action": torch.zeros(b, dtype=torch.long), "state": torch.zeros(b, dtype=torch.long),
                     "new_cell": torch.zeros(b, 1, dtype=torch.bool),
                     "step_count": torch.ones(b, 1, dtype=torch.long), "observation": obs}, [b])
    mod = dqn.StagnationEpsilon(b, 1.0, window=1, repeat_limit=10, obstacle_channel=0)
    seen = set()
    for _ in range(3):
        seen |= set(mod(td.clone())["action"].tolist())
    assert seen == {1, 3}  # only down and right are ever drawn


def _episode_batch():
    # one env, five steps, rewards 1..5, the episode ends (terminated) at the third step
    t = 5
    done = torch.tensor([0, 0, 1, 0, 0]).bool().reshape(1, t, 1)
    return TensorDict({
        "observation": torch.arange(t).reshape(1, t, 1).float(), "action": torch.zeros(1, t, dtype=torch.long),
        "next": {"observation": torch.arange(1, t + 1).reshape(1, t, 1).float(),
                 "reward": torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).reshape(1, t, 1),
                 "done": done, "terminated": done.clone()},
    }, [1, t])


def test_n_step_transitions_by_hand():
    out = dqn.n_step_transitions(_episode_batch(), gamma=0.5, n=3)
    # windows: t0 = steps 0-2 (ends at the terminal step), t1 = 1-2, t2 = 2, t3 = 3-4 (batch end), t4 = 4
    torch.testing.assert_close(out["next", "reward"].flatten(), torch.tensor([1 + 1 + 0.75, 2 + 1.5, 3.0, 4 + 2.5, 5.0]))
    assert out["steps_to_next_obs"].flatten().tolist() == [3, 2, 1, 2, 1]
    assert out["next", "observation"].flatten().tolist() == [3.0, 3.0, 3.0, 5.0, 5.0]
    # a window that reaches the terminal step is terminal (no bootstrap from the terminal observation)
    assert out["next", "terminated"].flatten().tolist() == [True, True, True, False, False]
    assert out["next", "done"].flatten().tolist() == [True, True, True, False, False]
    same = dqn.n_step_transitions(_episode_batch(), gamma=0.5, n=1)
    assert same["next", "reward"].flatten().tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_n_step_target_uses_gamma_to_the_k():
    # DQNLoss's TD(0) estimator reads steps_to_next_obs: target = R_n + gamma**k * (1 - terminated) * V(next)
    cfg = _cfg("dqn.n_step=3", "dqn.gamma=0.5", "dqn.double_dqn=false")
    env = _env(cfg)
    learner = dqn.build_learner(cfg, env)
    batch = TensorDict({"reward": torch.tensor([[2.0]]), "done": torch.tensor([[False]]),
                        "terminated": torch.tensor([[False]])}, [1])
    td = TensorDict({"next": batch, "steps_to_next_obs": torch.tensor([[3]])}, [1])
    target = learner.loss.value_estimator.value_estimate(td, next_value=torch.tensor([[8.0]]))
    torch.testing.assert_close(target, torch.tensor([[2.0 + 0.125 * 8.0]]))


@pytest.mark.parametrize("n_step", [1, 3])
def test_fused_loss_equals_dqnloss(n_step):
    cfg = _cfg("dqn.double_dqn=true", f"dqn.n_step={n_step}")
    env = _env(cfg)
    learner, batch = _fixed_batch(cfg, env)
    if n_step > 1:
        batch = dqn.n_step_transitions(batch.reshape(env.B, -1), cfg.dqn.gamma, n_step).reshape(-1)
    fused_cfg = _cfg("dqn.double_dqn=true", "dqn.fused_forward=true", f"dqn.n_step={n_step}")
    fused = dqn.build_learner(fused_cfg, env)
    assert type(fused.loss).__name__ == "FusedDQNLoss"
    fused.loss.load_state_dict(learner.loss.state_dict())
    a, b = batch.clone(), batch.clone()
    la, lb = learner.loss(a)["loss"], fused.loss(b)["loss"]
    torch.testing.assert_close(la, lb)
    torch.testing.assert_close(a["td_error"], b["td_error"])
    la.backward()
    lb.backward()
    for pa, pb in zip(learner.loss.value_network_params.values(True, True),
                      fused.loss.value_network_params.values(True, True)):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("ratio,frames,debt,want", [(0.0, 256, 0.0, 4), (1 / 256, 1024, 0.0, 4),
                                                    (0.3, 10, 0.5, 3), (0.001, 100, 0.0, 0)])
def test_updates_due(ratio, frames, debt, want):
    cfg = _cfg(f"dqn.replay_ratio={ratio}", "dqn.updates_per_batch=4")
    assert dqn.updates_due(cfg.dqn, frames, debt) == want


@pytest.mark.parametrize("batch", [1, 5])
def test_dueling_head_is_value_plus_centred_advantage(batch):
    cfg = _cfg("dqn.dueling=true")
    net = dqn.make_qnet(cfg, 6)
    x = torch.randint(0, 256, (batch, 6, 5, 5), dtype=torch.uint8)
    q = net(x)
    f = net.features(x.float() / 255.0)
    v, adv = net.value_head(f), net.head(f)
    torch.testing.assert_close(q, v + adv - adv.mean(-1, keepdim=True))
    torch.testing.assert_close(q.mean(-1, keepdim=True), v)


@pytest.mark.slow
@pytest.mark.parametrize("batch", [1, 3])
def test_eval_policy_chain_matches_the_torchrl_actor(batch):
    """GreedyQ + PolicyChain (the evaluated policy) act exactly as QValueActor in a
    TensorDictSequential: the same actions, step for step, with memory and loop breaker."""
    from tensordict.nn import TensorDictSequential

    from permqn.learners import checkpoint_policy
    from permqn.evaluation.episodes import run_episodes
    from permqn.common.maps import RandomMaps

    grid = RandomMaps(20, 20, 0.2).sample(1, torch.Generator().manual_seed(4))[0].numpy()
    env_kwargs, make = checkpoint_policy("permqn/data/models/cnn-dqn.pt")

    def run(torchrl_actor):
        env = CoverageEnv(grid, batch_size=[batch], seed=7, max_steps=300, **env_kwargs)
        policy = make(env)
        assert isinstance(policy, dqn.PolicyChain) and isinstance(policy.steps[0], dqn.GreedyQ)
        if torchrl_actor:
            policy = TensorDictSequential(dqn.make_actor(policy.steps[0].qnet, env), *policy.steps[1:])
        return run_episodes(env, policy, record_paths=True)

    (eps_new, paths_new), (eps_old, paths_old) = run(False), run(True)
    assert torch.equal(paths_new, paths_old)
    assert eps_new == eps_old
