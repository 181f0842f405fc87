"""Tests of ``eval.py`` (docs/spec.md#command-line): outputs, reproducibility and bad input.

One module fixture runs every command line of this file: a few as real processes, started at once
(the exit code and stderr of the command itself), the rest through the same entry point in this
process (each process would spend seconds importing torch); the tests then read each run's exit
code, output and files.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from permqn.evaluation.metrics import METRICS

# module-scoped fixtures: the whole file runs in one xdist worker (make test: pytest -n 2 --dist loadgroup)
pytestmark = pytest.mark.xdist_group("test_eval_cli")

REPO = Path(__file__).resolve().parents[1]
MAP_32 = REPO / "permqn" / "data" / "maps" / "random-32-32-20.map"

# A small MovingAI map for the cheap runs (8 x 8, '@' obstacles).
SMALL_MAP = """type octile
height 8
width 8
map
........
.@@..@..
.@......
....@@..
..@.....
..@..@@.
........
...@....
"""


def _write_inputs(root: Path) -> dict:
    """The input files of the runs: maps and checkpoints, good and bad."""
    files = {
        "small": root / "small.map",
        "malformed": root / "malformed.map",
        "nofree": root / "walls.map",
        "corrupt": root / "corrupt.pt",
        "foreign": root / "foreign.pt",
    }
    files["small"].write_text(SMALL_MAP)
    # The header promises 3 rows, the body has 1.
    files["malformed"].write_text("type octile\nheight 3\nwidth 2\nmap\n..\n")
    files["nofree"].write_text("type octile\nheight 2\nwidth 3\nmap\n@@@\n@@@\n")
    files["corrupt"].write_bytes(np.random.default_rng(0).bytes(256))
    torch.save({"weights": torch.zeros(3)}, files["foreign"])  # a valid torch file, not ours
    return files


def _cases(root: Path, files: dict) -> dict:
    """name -> eval.py arguments (before the per-run --json/--plot)."""
    small = str(files["small"])
    return {
        "frontier32": ["--policy", "frontier", "--maps", str(MAP_32), "--episodes", "3", "--seed", "0"],
        "frontier_small_a": ["--policy", "frontier", "--maps", small, "--episodes", "2", "--seed", "0"],
        "frontier_small_b": ["--policy", "frontier", "--maps", small, "--episodes", "2", "--seed", "0"],
        "random_seed0": ["--policy", "random", "--maps", small, "--episodes", "2", "--seed", "0"],
        "random_seed1": ["--policy", "random", "--maps", small, "--episodes", "2", "--seed", "1"],
        # Bad input: (0, 10) of random-32-32-20 is an '@' (first map row: "..........@").
        "err_malformed": ["--policy", "frontier", "--maps", str(files["malformed"])],
        "err_nofree": ["--policy", "frontier", "--maps", str(files["nofree"])],
        "err_start": ["--policy", "frontier", "--maps", str(MAP_32), "--start", "0", "10"],
        "err_missing_ckpt": ["--policy", str(root / "nope.pt"), "--maps", small],
        "err_corrupt_ckpt": ["--policy", str(files["corrupt"]), "--maps", small],
        "err_foreign_ckpt": ["--policy", str(files["foreign"]), "--maps", small],
        "err_missing_map": ["--policy", "frontier", "--maps", str(root / "missing.map")],
        "err_style_alone": ["--policy", "frontier", "--maps", small, "--random-style", "rooms"],
        "rooms": ["--policy", "warnsdorff", "--random", "14", "14", "0.0", "2", "--random-style", "rooms",
                  "--episodes", "1", "--seed", "4"],
    }


#: The cases run as real processes (the exit code and stderr of the command itself); the others call
#: the same entry point in this process, which is what a process would run after importing torch.
SUBPROCESS = {"frontier32", "err_malformed", "err_corrupt_ckpt"}


def _in_process(args: list) -> tuple[int, str, str]:
    """``permqn.cli.eval.run`` on ``args``: ``(exit code, stdout, stderr)``."""
    from permqn.cli import eval as eval_cli
    from permqn.common.errors import cli_errors

    out, err, rc = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            with cli_errors():
                eval_cli.main(args)
        except SystemExit as stop:
            rc = stop.code
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("eval_cli")
    files = _write_inputs(root)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # many processes share few cores
    procs, results = {}, {}
    for name, args in _cases(root, files).items():
        out = root / name
        out.mkdir()
        args = [*args, "--json", str(out / "out.json"), "--plot", str(out / "plots")]
        if name in SUBPROCESS:
            procs[name] = (out, subprocess.Popen([sys.executable, "eval.py", *args], cwd=REPO, env=env, text=True,
                                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        else:
            rc, stdout, stderr = _in_process(args)
            results[name] = {"rc": rc, "stdout": stdout, "stderr": stderr, "dir": out, "files": files}
    deadline = time.monotonic() + 600
    for name, (out, proc) in procs.items():
        try:
            stdout, stderr = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
        results[name] = {"rc": proc.returncode, "stdout": stdout, "stderr": stderr, "dir": out, "files": files}
    return results


def _json(run: dict) -> dict:
    assert run["rc"] == 0, run["stderr"]
    return json.loads((run["dir"] / "out.json").read_text())


def _without_wall(result: dict) -> dict:
    result = json.loads(json.dumps(result))
    for row in result["per_map"]:
        row.pop("wall_s", None)
    return result


@pytest.mark.slow
def test_frontier_json_shape_and_full_coverage(runs):
    result = _json(runs["frontier32"])
    assert result["policy"] == "frontier" and result["seed"] == 0
    (row,) = result["per_map"]
    assert row["map"] == "random-32-32-20"
    # 819 free cells, counted from the file with a shell in tests/test_maps.py (one component).
    assert row["n_free"] == 819 and row["episodes"] == 3
    for key in METRICS:
        assert key in row, key
        assert key in result["aggregate"], key
    assert row["coverage"] == 1.0 and row["success"] == 1.0
    assert result["aggregate"]["coverage"] == 1.0
    assert row["steps_ratio"] >= 1.0  # steps / (n_free - 1) cannot be below 1 at full coverage


@pytest.mark.slow
def test_frontier_writes_one_png(runs):
    assert runs["frontier32"]["rc"] == 0
    pngs = sorted((runs["frontier32"]["dir"] / "plots").iterdir())
    assert [p.name for p in pngs] == ["random-32-32-20.png"]
    assert pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_same_seed_same_json(runs):
    a, b = _json(runs["frontier_small_a"]), _json(runs["frontier_small_b"])
    assert _without_wall(a) == _without_wall(b)
    assert a["per_map"][0]["map"] == "small"


@pytest.mark.slow
def test_random_policy_depends_on_seed(runs):
    a, b = _json(runs["random_seed0"]), _json(runs["random_seed1"])
    assert a["policy"] == "random" and (a["seed"], b["seed"]) == (0, 1)
    assert _without_wall(a)["per_map"] != _without_wall(b)["per_map"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "case, named, problem",
    [
        ("err_malformed", "malformed.map", "height"),
        ("err_nofree", "walls.map", "no free cell"),
        ("err_start", "random-32-32-20.map", "obstacle"),
        ("err_missing_ckpt", "nope.pt", "not found"),
        ("err_corrupt_ckpt", "corrupt.pt", "checkpoint"),
        ("err_foreign_ckpt", "foreign.pt", "not a permqn checkpoint"),
        ("err_missing_map", "missing.map", "no such file"),
        ("err_style_alone", "--random-style", "needs --random"),
    ],
)
def test_bad_input_exits_2_with_one_line(runs, case, named, problem):
    run = runs[case]
    assert run["rc"] == 2
    lines = run["stderr"].splitlines()
    assert len(lines) == 1, run["stderr"]
    assert lines[0].startswith("error: ") and named in lines[0] and problem in lines[0]
    assert "Traceback" not in run["stderr"]
    assert not (run["dir"] / "out.json").exists()
    plots = run["dir"] / "plots"
    assert not plots.exists() or not any(plots.iterdir())


@pytest.mark.slow
def test_random_style_rooms_names_and_covers_floor_plans(runs):
    result = _json(runs["rooms"])
    assert [r["map"] for r in result["per_map"]] == ["rooms-14-14-0.0-0", "rooms-14-14-0.0-1"]
    assert all(r["coverage"] == 1.0 for r in result["per_map"])


def test_input_error_survives_pickling():
    # Raised inside a worker process (bench/ablation_dqn.py --jobs 2), it must reach the parent.
    import pickle

    from permqn.common.errors import InputError

    err = pickle.loads(pickle.dumps(InputError("configs/x.yaml", "bad value")))
    assert isinstance(err, InputError) and str(err) == "configs/x.yaml: bad value"
    assert (err.source, err.problem) == ("configs/x.yaml", "bad value")
