"""Collection backends (permqn.envs.collectors): direct, multi-process and Ray collectors of the DQN
policy collect batches of the right shape, take the learner's new weights, and recall from the
workers' own trajectory memories."""

import functools

import pytest
import torch
from tensordict.nn import TensorDictSequential

from permqn.learners.dqn import (
    WORKER_SEED_STRIDE, InitFlag, worker_env, make_actor, make_memory_module, make_qnet,
)
from permqn.envs.collectors import WorkerMemoryRecall, as_rows, make_collector
from permqn.common.config import load_config
from permqn.envs.coverage import make_env
from permqn.common.errors import InputError


B, WORKERS, T = 3, 2, 8
FPB = B * WORKERS * T


def _cfg():
    return load_config(None, [
        "mode=dqn", "dqn.channels=[8, 16]", "dqn.hidden=32", "env.obs_crop=5", "env.obs_scales=[1, 3]",
        "env.random_height=6", "env.random_width=6", "env.batch_size=3", "env.budget_factor=1.0",
        "memory.window=3", "memory.repeat_limit=1",
    ])


def _parts(cfg, backend):
    """(learner-side env, qnet, policy, collector) of a random-action (eps = 1) DQN policy."""
    from torchrl.modules import EGreedyModule

    env = make_env(cfg.env, cfg.reward, seed=0)
    qnet = make_qnet(cfg, env.n_channels)
    egreedy = EGreedyModule(env.full_action_spec_unbatched["action"], eps_init=1.0, eps_end=1.0)
    memory_module = make_memory_module(cfg, env.B, env.channel_names)
    key = f"test-{backend}"
    recall = memory_module if backend == "direct" else WorkerMemoryRecall(memory_module, key)
    policy = TensorDictSequential(make_actor(qnet, env), egreedy, InitFlag(), recall)
    if backend == "direct":
        fns, fpb = env, B * T
    else:
        fns = [functools.partial(worker_env, cfg.env, cfg.reward, w * WORKER_SEED_STRIDE, "cpu", key, cfg.memory,
                                 list(env.channel_names)) for w in range(WORKERS)]
        fpb = FPB
    collector = make_collector(backend, fns, policy, frames_per_batch=fpb)
    return env, qnet, egreedy, memory_module.memory, collector


def _check_backend(backend, rows):
    cfg = _cfg()
    env, qnet, egreedy, memory, collector = _parts(cfg, backend)
    try:
        it = iter(collector)
        recalled = 0
        for i in range(6):
            data = as_rows(next(it))
            assert data.shape == torch.Size([rows, T])
            assert data["observation"].shape == (rows, T, env.n_channels, 5, 5)
            assert data["next", "reward"].shape[:2] == (rows, T)
            # every robot's step counter advances by one per frame, through resets
            steps = data["step_count"].reshape(rows, T)
            nxt = data["next", "step_count"].reshape(rows, T)
            done = data["next", "done"].reshape(rows, T)
            assert bool(((nxt == steps + 1) | done).all())
            recalled += int(data["recalled"].sum())
        # 6 x 8 steps on 6x6 maps with a 36-step budget: episodes finish and random actions stagnate.
        # The learner's memory is never fed here: in-process (direct) nothing can be recalled, while
        # the workers recall from the memories their own envs' EpisodeRecorders fill
        assert len(memory) == 0
        assert (recalled > 0) == (backend != "direct")
        # new weights and a new epsilon reach the workers with update_policy_weights_()
        with torch.no_grad():
            for p in qnet.parameters():
                p.add_(torch.randn_like(p))
        egreedy.eps.fill_(0.0)
        collector.update_policy_weights_()
        data = as_rows(next(it))
        with torch.no_grad():
            expected = qnet(data["observation"])
        # (the workers' convolutions run on other batch shapes: float rounding differs)
        torch.testing.assert_close(data["action_value"], expected, atol=1e-3, rtol=1e-3)
        greedy = data["action"] == data["action_value"].argmax(-1)
        assert bool((greedy | data["recalled"]).all())
    finally:
        collector.shutdown()


@pytest.mark.slow
def test_direct_backend():
    _check_backend("direct", B)


@pytest.mark.slow
def test_multi_backend():
    _check_backend("multi", B * WORKERS)


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'permqn[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_ray_backend(local_ray):
    _check_backend("ray", B * WORKERS)


def test_backend_errors():
    cfg = _cfg()
    with pytest.raises(InputError, match="collector.workers"):
        load_config(None, ["collector.workers=2"])
    with pytest.raises(InputError, match="collector.workers: must be >= 1"):
        load_config(None, ["collector.backend=multi", "collector.workers=0"])
    with pytest.raises(InputError, match="not one of"):
        load_config(None, ["collector.backend=mpi"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    with pytest.raises(InputError, match="multiple of collector.workers"):
        make_collector("multi", [lambda: env] * 2, None, frames_per_batch=3)


def test_missing_ray_is_a_one_line_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    from permqn.envs.collectors import require_ray

    with pytest.raises(InputError, match=r"pip install 'permqn\[ray\]'") as err:
        require_ray()
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_train_with_multi_backend(tmp_path):
    """train.py end to end on 2 worker processes: batches of both workers' robots, learning, counts."""
    from permqn.cli import train
    from permqn.common.checkpoint import read_checkpoint

    tiny = ["env.random_height=[6, 9]", "env.random_width=[6, 9]", "env.batch_size=4", "env.budget_factor=0.5",
            "dqn.channels=[8, 16]", "dqn.hidden=32", "dqn.frames_per_batch=64", "dqn.warmup_frames=64",
            "dqn.updates_per_batch=2", "dqn.eps_frames=256", "dqn.eval_random=[[7, 7, 0.1, 1]]",
            "replay.capacity=2000", "replay.batch_size=16", "train.total_frames=256", "train.eval_every=0",
            "train.eval_episodes=1", "logging.progress=false", "logging.tensorboard=false", "memory.window=4",
            "collector.backend=multi", "collector.workers=2", "dqn.replay_ratio=0"]
    train.main(["--config", "configs/dqn.yaml", "--run-dir", str(tmp_path / "run"), *tiny])
    ckpt = read_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["frames"] == 256 and ckpt["updates"] == 2 * 4 and ckpt["final"]
    # 8 robots on 6-9 maps with a 0.5 x n_free budget (at most 41 steps) finish episodes in 32 steps
    assert ckpt["episodes"] > 0 and ckpt["memory"]


def test_frames_per_batch_must_cover_all_workers(tmp_path):
    from permqn.cli import train

    with pytest.raises(InputError, match="env.batch_size x collector.workers"):
        train.main(["--config", "configs/dqn.yaml", "--run-dir", str(tmp_path / "run"), "env.batch_size=4",
                    "dqn.frames_per_batch=36", "collector.backend=multi", "collector.workers=2",
                    "logging.progress=false", "logging.tensorboard=false"])
