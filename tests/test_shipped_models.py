"""Every shipped model loads by name and covers a shipped map, as ``eval.py --policy NAME`` runs it.

The policy and its env are built the way :mod:`permqn.cli.eval` builds them (the checkpoint's own
observation options, eval.py's defaults: energy budget 3 x n_free, no mission), so a model that
cannot be loaded, no longer matches the observation it was trained on, or has lost its skill fails
here. Every model runs a few steps in the fast tier, and a whole episode where that takes a second;
the mission models' whole episodes and eval.py itself are slow.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from permqn.common import names
from permqn.common.maps import shipped_map
from permqn.evaluation.episodes import evaluate_maps
from permqn.learners import checkpoint_policy

REPO = Path(__file__).resolve().parents[1]
MAP = "empty-32-32"
#: Greedy coverage of one seeded episode on MAP under eval.py's defaults. ``cnn-mission`` is the
#: DQN trained for the return and recharge missions (docs/missions.md): without a mission it
#: stops short of full coverage (0.933 at seed 0), and the test asks for at least 0.9.
COVERAGE = {"cnn-mission": 0.9}


@pytest.fixture(autouse=True)
def one_thread():
    """As eval.py on the CPU: small batches step faster on one torch thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _evaluate(name: str, max_steps=None) -> dict:
    env_kwargs, make = checkpoint_policy(names.model_path(name))
    # as eval.py without --return-to-base / --recharge / --dynamic-obstacles
    env_kwargs = dict(env_kwargs, dock=bool(env_kwargs.get("dock", False)), recharge=0, charge_steps=1,
                      dynamic_obstacles=0)
    if max_steps is not None:
        env_kwargs["max_steps"] = max_steps
    result, _ = evaluate_maps(make, [shipped_map(MAP)], episodes=1, seed=0, env_kwargs=env_kwargs)
    return result["aggregate"]


def test_the_models_are_shipped():
    assert {"cnn-default", "window-es"} <= set(names.model_names())


def test_the_team_models_are_shipped_and_of_a_team_kind():
    from permqn.common.checkpoint import read_checkpoint

    assert set(names.TEAM_MODELS) <= set(names.model_names())
    for name in names.model_names():
        kind = read_checkpoint(names.model_path(name))["kind"]
        assert (kind in names.TEAM_KINDS) == (name in names.TEAM_MODELS) == names.is_team_model(name)


def test_shipped_team_model_covers_a_map_with_four_robots():
    from permqn.evaluation.team_episodes import evaluate_team_maps
    from permqn.learners import team_checkpoint_policy

    for name in names.TEAM_MODELS:
        result, _ = evaluate_team_maps(team_checkpoint_policy(names.model_path(name)), [shipped_map(MAP)], robots=4,
                                       episodes=1, seed=0)
        assert result["aggregate"]["coverage"] == 1.0
        assert result["aggregate"]["makespan_ratio"] < 1.2


SINGLE = [n for n in names.model_names() if n not in names.TEAM_MODELS]


@pytest.mark.parametrize("name", SINGLE)
def test_shipped_model_loads_by_name_and_explores(name):
    row = _evaluate(name, max_steps=20)
    assert row["steps"] == 20
    assert row["coverage"] > 15 / (32 * 32)  # a new cell on most steps of an empty room


#: Whole episodes that take seconds: the mission models (an ensemble; a long unfinished episode).
SLOW_EPISODES = {"cnn-mission", "cnn-mission-guided"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_EPISODES else n
                                  for n in SINGLE])
def test_shipped_model_covers_a_shipped_map(name):
    assert _evaluate(name)["coverage"] >= COVERAGE.get(name, 1.0)


@pytest.mark.slow
def test_eval_cli_runs_the_default_model_by_name(tmp_path):
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, "eval.py", "--policy", "cnn-default", "--maps", str(shipped_map(MAP)),
                           "--seed", "0", "--json", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["policy"] == "cnn-default"
    assert result["aggregate"]["coverage"] == 1.0
