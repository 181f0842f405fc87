"""Parallel evaluation (evaluate_maps(workers=N), eval.py --workers N) gives the serial JSON."""

import json
from pathlib import Path

import pytest

from permqn.cli import eval as eval_cli
from permqn.planners import make_baseline
from permqn.evaluation.episodes import evaluate_maps

ROOT = Path(__file__).resolve().parents[1]
MAPS = [ROOT / "permqn/data/maps/random-32-32-10.map", ROOT / "permqn/data/maps/empty-32-32.map"]
SMALL = dict(obs_crop=3, obs_scales=(1,), obs_global=False)


def _without_times(result: dict) -> dict:
    """The result without ``wall_s`` (a measured time: it differs between any two runs)."""
    return {**result, "per_map": [{k: v for k, v in row.items() if k != "wall_s"} for row in result["per_map"]]}


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["frontier"])
def test_workers_give_the_serial_result(policy):
    make = lambda env: make_baseline(policy, env, seed=4)  # noqa: E731  (a closure, as eval.py's)
    kwargs = dict(episodes=3, seed=4, budget_factor=0.5, random_maps=(12, 12, 0.2, 2), env_kwargs=SMALL)
    serial, _ = evaluate_maps(make, MAPS, **kwargs)
    parallel, _ = evaluate_maps(make, MAPS, workers=2, **kwargs)
    assert [r["map"] for r in parallel["per_map"]] == [r["map"] for r in serial["per_map"]]
    assert len(serial["per_map"]) == 4
    assert _without_times(parallel) == _without_times(serial)


@pytest.mark.slow
def test_eval_cli_workers(tmp_path, capsys):
    args = ["--policy", "permqn/data/models/cnn-dqn.pt", "--maps", *map(str, MAPS), "--episodes", "2", "--seed", "1",
            "--budget-factor", "0.3"]
    eval_cli.main([*args, "--json", str(tmp_path / "serial.json")])
    eval_cli.main([*args, "--workers", "2", "--json", str(tmp_path / "parallel.json")])
    serial = json.loads((tmp_path / "serial.json").read_text())
    parallel = json.loads((tmp_path / "parallel.json").read_text())
    assert _without_times(parallel) == _without_times(serial)


def test_workers_must_be_positive():
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match="--workers"):
        eval_cli.main(["--policy", "random", "--maps", str(MAPS[0]), "--workers", "0"])
