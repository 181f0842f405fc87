"""eval.py --robots K: the team evaluation, its JSON and GIF, and its one-line input errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from conftest import run_script
from permqn.cli.eval import main
from permqn.common.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--random", "8", "8", "0.1", "1"]


@pytest.mark.parametrize("argv,option", [
    (["--policy", "coordinated-frontier", "--robots", "0"], "--robots"),
    (["--policy", "frontier-team", "--robots", "65"], "--robots"),
    (["--policy", "frontier", "--robots", "2"], "--policy"),
    (["--policy", "frontier", "--comm-range", "2"], "--comm-range"),
    (["--policy", "frontier-team", "--robots", "2", "--comm-range", "-1"], "--comm-range"),
    (["--policy", "frontier-team", "--robots", "70", "--random", "3", "3", "0.0", "1"], "--robots"),
    (["--policy", "frontier-team", "--robots", "10", "--random", "3", "3", "0.0", "1"], "--robots"),
    (["--policy", "frontier-team", "--robots", "2", "--workers", "2"] + TINY, "--workers"),
])
def test_bad_team_inputs_name_the_option(argv, option):
    with pytest.raises(InputError) as err:
        main(argv)
    assert err.value.source == option


def test_team_json_in_process(tmp_path):
    out = tmp_path / "team.json"
    main(["--policy", "coordinated-frontier", "--robots", "3", "--episodes", "2", "--json", str(out),
          "--gif", str(tmp_path / "team.gif"), "--animate", str(tmp_path)] + TINY)
    res = json.loads(out.read_text())
    assert res["robots"] == 3 and res["policy"] == "coordinated-frontier"
    agg = res["aggregate"]
    for key in ("makespan", "makespan_ratio", "coverage", "overlap", "idle_steps", "total_steps"):
        assert key in agg and f"{key}_std" in agg and agg[f"{key}_count"] == 2
    ep = res["per_map"][0]["per_episode"][0]
    assert len(ep["robot_steps"]) == 3 and len(ep["robot_energy_used"]) == 3
    assert (tmp_path / "team.gif").stat().st_size > 0
    assert (tmp_path / "random-8-8-0.1-0.gif").stat().st_size > 0  # --animate: one per map


def _eval(*args, cwd, process: bool = False):
    """``eval.py ARGS`` in ``cwd``: a real process with ``process``, else its entry point in this one."""
    if process:
        return subprocess.run([sys.executable, str(ROOT / "eval.py"), *args], cwd=cwd, capture_output=True,
                              text=True, timeout=300)
    rc, stdout, stderr = run_script("permqn.cli.eval", list(args), cwd=cwd)
    return SimpleNamespace(returncode=rc, stdout=stdout, stderr=stderr)


@pytest.mark.slow
def test_one_robot_with_a_single_robot_policy_keeps_todays_json(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    base = ["--policy", "frontier", "--episodes", "1"] + TINY
    assert _eval(*base, "--json", str(a), cwd=tmp_path).returncode == 0
    assert _eval(*base, "--robots", "1", "--json", str(b), cwd=tmp_path).returncode == 0
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    for r in (ra, rb):
        for row in r["per_map"]:
            row.pop("wall_s")
    assert ra == rb


@pytest.mark.slow
def test_team_eval_subprocess_gif_and_error(tmp_path):
    r = _eval("--policy", "frontier-team", "--robots", "2", "--json", "t.json", "--gif", "t.gif", *TINY, cwd=tmp_path,
              process=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "t.gif").is_file() and json.loads((tmp_path / "t.json").read_text())["robots"] == 2
    r = _eval("--policy", "frontier-team", "--robots", "65", *TINY, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--robots" in r.stderr
    assert "Traceback" not in r.stderr
