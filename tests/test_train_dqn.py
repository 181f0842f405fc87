"""A tiny ``train.py --config configs/dqn.yaml`` end to end: checkpoint, metrics, resume, evaluation."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from permqn.cli import train
from permqn.common.checkpoint import read_checkpoint
from permqn.learners import checkpoint_policy
from permqn.common.config import load_config

# module-scoped fixtures: the whole file runs in one xdist worker (make test: pytest -n 2 --dist loadgroup)
pytestmark = pytest.mark.xdist_group("test_train_dqn")

ROOT = Path(__file__).resolve().parents[1]

TINY = [
    "env.random_height=[6, 9]", "env.random_width=[6, 9]", "env.batch_size=4", "env.budget_factor=1.5",
    "dqn.channels=[8, 16]", "dqn.hidden=32", "dqn.frames_per_batch=64", "dqn.warmup_frames=64",
    "dqn.updates_per_batch=2", "dqn.eps_frames=256", "dqn.eval_random=[[7, 7, 0.1, 1]]",
    "replay.capacity=2000", "replay.batch_size=16", "train.total_frames=384", "train.eval_every=192",
    "train.eval_episodes=1", "train.checkpoint_every=128", "logging.progress=false", "memory.window=4",
    "dqn.replay_ratio=0", "dqn.n_step=1", "replay.capacity=2000",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("dqn") / "run"
    train.main(["--config", str(ROOT / "configs/dqn.yaml"), "--run-dir", str(run_dir), *TINY, "train.stop_at=192"])
    return run_dir


@pytest.mark.slow
def test_stopped_run_writes_checkpoint_and_metrics(run):
    ckpt = read_checkpoint(run / "checkpoint.pt")  # weights_only=True
    assert ckpt["kind"] == "dqn" and ckpt["frames"] == 192 and not ckpt["final"]
    guide = load_config(ROOT / "configs/dqn.yaml").env.obs_guide
    assert ckpt["env_kwargs"] == {"obs_crop": 11, "obs_scales": [1, 3, 9], "obs_global": True, "obs_guide": guide}
    # 3 batches of 64 frames; the first one already completes the 64 warm-up frames: 3 x 2 updates
    assert ckpt["updates"] == 2 * (192 // 64)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["seed"] == 0 and {"coverage", "steps_ratio", "success"} <= set(metrics["aggregate"])
    assert list((run / "tensorboard").rglob("events.out.tfevents.*"))


@pytest.mark.slow
def test_resume_continues_to_total_frames(run):
    train.main(["--resume", str(run), "train.stop_at=0"])  # the stored config stopped at 192
    ckpt = read_checkpoint(run / "checkpoint.pt")
    assert ckpt["frames"] == 384 and ckpt["final"]
    assert ckpt["updates"] == 2 * (384 // 64)  # 6 more after the resume (warm-up again: 64 frames)
    from permqn.learners.dqn import read_scalars

    tags = read_scalars(run)
    for tag in ("train/loss", "train/epsilon", "train/buffer_size", "train/recalls", "time/env_steps_per_s",
                "eval/coverage", "eval/steps_ratio"):
        assert tag in tags, tag


@pytest.mark.slow
def test_checkpoint_runs_on_any_map_size(run):
    from permqn.evaluation.episodes import evaluate_maps

    env_kwargs, make_policy = checkpoint_policy(run / "checkpoint.pt")
    grids = [np.zeros((5, 7), dtype=bool), np.zeros((40, 40), dtype=bool)]
    for i, grid in enumerate(grids):
        path = run / f"m{i}.npy"
        np.save(path, grid)
    result, _ = evaluate_maps(make_policy, [run / "m0.npy", run / "m1.npy"], episodes=1, seed=0,
                              budget_factor=0.2, env_kwargs=env_kwargs)
    assert [r["n_free"] for r in result["per_map"]] == [35, 1600]
    assert all(0 < r["coverage"] <= 1 for r in result["per_map"])


def test_bad_config_value_is_an_input_error(tmp_path):
    from permqn.common.errors import InputError

    with pytest.raises(InputError):
        train.main(["--config", str(ROOT / "configs/dqn.yaml"), "--run-dir", str(tmp_path / "r"),
                    "dqn.frames_per_batch=63", *TINY[:2]])


@pytest.mark.slow
def test_keep_best_writes_the_best_evaluation(tmp_path):
    from permqn.learners.dqn import selection_score

    run_dir = tmp_path / "best"
    train.main(["--config", str(ROOT / "configs/dqn.yaml"), "--run-dir", str(run_dir), *TINY,
                "train.eval_every=128", "train.keep_best=true"])
    best = json.loads((run_dir / "best.json").read_text())
    assert best["score"] == pytest.approx(selection_score(best["aggregate"]))
    assert best["frames"] in (128, 256, 384)
    ckpt = read_checkpoint(run_dir / "best.pt")  # weights_only=True
    assert ckpt["kind"] == "dqn" and "optimizer" not in ckpt and "qnet" in ckpt
    # The checkpoint of the whole run remembers the best score (for --resume).
    assert read_checkpoint(run_dir / "checkpoint.pt")["best_score"] == pytest.approx(best["score"])
    env_kwargs, make_policy = checkpoint_policy(run_dir / "best.pt")
    assert env_kwargs["obs_guide"] == load_config(ROOT / "configs/dqn.yaml").env.obs_guide


def test_selection_score():
    from permqn.learners.dqn import selection_score

    assert selection_score({"coverage": 1.0, "steps_ratio": 2.0}) == pytest.approx(0.9)
    assert selection_score({"coverage": 0.95, "steps_ratio": 1.0}) == pytest.approx(0.9)
    assert selection_score({"coverage": None, "steps_ratio": None}) == float("-inf")


@pytest.mark.slow
def test_replay_ratio_and_n_step_run(tmp_path):
    # replay ratio 0.02 updates per frame over 6 batches of 64 frames: floor(384 * 0.02) = 7 updates
    run_dir = tmp_path / "rr"
    train.main(["--config", str(ROOT / "configs/dqn.yaml"), "--run-dir", str(run_dir), *TINY,
                "dqn.replay_ratio=0.02", "dqn.n_step=3", "train.eval_every=0", "env.batch_size=8"])
    ckpt = read_checkpoint(run_dir / "checkpoint.pt")
    assert ckpt["frames"] == 384 and ckpt["updates"] == 7
    assert ckpt["update_debt"] == pytest.approx(384 * 0.02 - 7)


@pytest.mark.slow
def test_learning_rate_falls_linearly_to_lr_end(tmp_path):
    from permqn.learners.dqn import learning_rate_at

    assert learning_rate_at(1e-3, None, 500, 1000) == 1e-3
    assert learning_rate_at(1e-3, 0.0, 250, 1000) == pytest.approx(7.5e-4)
    assert learning_rate_at(1e-3, 1e-4, 2000, 1000) == pytest.approx(1e-4)  # held at lr_end after the total
    # a run: the last update happens at 384 frames of 384, so the optimizer ends at lr_end
    run_dir = tmp_path / "lr"
    train.main(["--config", str(ROOT / "configs/dqn.yaml"), "--run-dir", str(run_dir), *TINY,
                "dqn.lr=0.001", "dqn.lr_end=0.0002", "train.eval_every=0"])
    ckpt = read_checkpoint(run_dir / "checkpoint.pt")
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == pytest.approx(2e-4)


def test_negative_lr_end_is_an_input_error(tmp_path):
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match="dqn.lr_end"):
        load_config(ROOT / "configs/dqn.yaml", ["dqn.lr_end=-0.1"])
