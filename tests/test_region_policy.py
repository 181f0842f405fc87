"""Region decisions as a per-step policy: the same steps as the macro env, the nearest-region rule
walking warnsdorff's steps, and a region checkpoint under eval.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from permqn.cli.eval import main as eval_main
from permqn.envs.coverage import CoverageEnv
from permqn.envs.regions import RegionEnv
from permqn.evaluation.episodes import run_episodes
from permqn.learners import checkpoint_policy
from permqn.learners.region_qnet import (NearestRegionPolicy, QRegionStepPolicy, RegionPolicy, RegionQNet,
                                         RegionTrainConfig, train_regions)
from permqn.planners import make_baseline

REPO = Path(__file__).resolve().parents[1]
MAP_32 = REPO / "permqn" / "data" / "maps" / "random-32-32-20.map"


def _grid(seed: int = 3, size: int = 14, density: float = 0.2) -> np.ndarray:
    g = np.random.default_rng(seed).random((size, size)) < density
    g[0, 0] = False
    return g


def _macro_episode(grid: np.ndarray, make_policy, region: int) -> tuple[list[int], list[int]]:
    """The low-level actions and the decisions of one RegionEnv episode from (0, 0)."""
    env = RegionEnv(CoverageEnv(grid, start=(0, 0), seed=0), region=region)
    policy = make_policy(env)
    td = env.reset()
    actions, decisions = [], []
    while True:
        td = policy(td)
        decisions.append(int(env._valid_target(0, int(td["action"]))))
        nxt = env.step(td)["next"]
        actions += env.last_actions[0]
        if bool(nxt["done"]):
            return actions, decisions
        td = nxt


def _step_episode(grid: np.ndarray, make_policy) -> tuple[list[int], object]:
    env = CoverageEnv(grid, start=(0, 0), seed=0, include_known_map=True)
    policy = make_policy(env)
    td = env.reset()
    actions = []
    while True:
        td = policy(td)
        actions.append(int(td["action"]))
        nxt = env.fast_step(td["action"], observation=False, reward=False)
        if bool(nxt["done"]):
            return actions, policy
        td = nxt


@pytest.mark.parametrize("seed", [3, 4])
def test_step_policy_walks_the_macro_env_episode_step_for_step(seed):
    grid = _grid(seed)
    torch.manual_seed(seed)
    net = RegionQNet(width=4, region=5).eval()
    macro, decisions = _macro_episode(grid, lambda env: RegionPolicy(net), region=5)
    steps, policy = _step_episode(grid, lambda env: QRegionStepPolicy(net, env))
    assert steps == macro
    assert policy.decisions[0] == decisions
    macro, decisions = _macro_episode(grid, NearestRegionPolicy, region=5)
    steps, policy = _step_episode(grid, lambda env: make_baseline("nearest-region", env))
    assert steps == macro


def test_nearest_region_walks_warnsdorffs_steps():
    grid = _grid(5, size=24)
    nearest, _ = _step_episode(grid, lambda env: make_baseline("nearest-region", env))
    warnsdorff, _ = _step_episode(grid, lambda env: make_baseline("warnsdorff", env))
    assert nearest == warnsdorff


def test_batched_step_policy_covers_every_episode():
    env = CoverageEnv(_grid(6, size=20), batch_size=(3,), seed=0, include_known_map=True)
    finals, _ = run_episodes(env, QRegionStepPolicy(RegionQNet(width=4, region=8), env))
    assert [f["coverage"] for f in finals] == [1.0, 1.0, 1.0]


def test_a_tiny_region_checkpoint_covers_a_shipped_map_under_eval(tmp_path):
    cfg = RegionTrainConfig(map_size=12, region=6, batch=2, macro_steps=6, warmup=4, batch_size=4,
                            updates_per_step=1, target_every=2, width=4, eval_every=0)
    train_regions(cfg, run_dir=tmp_path, tensorboard=False)
    ckpt = tmp_path / "checkpoint.pt"
    env_kwargs, make = checkpoint_policy(ckpt)
    assert isinstance(make(CoverageEnv(_grid(), **env_kwargs)), QRegionStepPolicy)
    out = tmp_path / "eval.json"
    eval_main(["--policy", str(ckpt), "--maps", str(MAP_32), "--episodes", "2", "--seed", "0", "--json", str(out)])
    result = json.loads(out.read_text())
    text = json.dumps(result)
    assert "coverage" in text
    covs = [v for k, v in _walk(result) if k == "coverage"]
    assert covs and all(c == pytest.approx(1.0) for c in covs)


def _walk(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, (int, float)):
                yield k, v
            else:
                yield from _walk(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v)
