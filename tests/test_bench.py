"""Smoke runs of the benchmark scripts (they print tables; nothing here asserts a timing)."""

import subprocess
import sys
from pathlib import Path

import pytest

#: subprocess runs only (train.py / benchmark scripts): the slow tier
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=300):
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_env_throughput_quick_with_guide():
    text = _run("bench/env_throughput.py", "--quick", "--guide")
    header = next(line for line in text.splitlines() if line.startswith("device"))
    assert "steps/s +guide" in header and "guide/plain" in header and "fused/torch ops" in header
    rows = [line.split() for line in text.splitlines()
            if line.strip().startswith("cpu") and "16x16" in line and "|" not in line]
    assert [r[2] for r in rows] == ["1", "8"]  # the two quick batch sizes
    assert all(len(r) == 17 for r in rows)
    assert all(float(r[14]) > 0 for r in rows)  # the fused rate over the torch-ops rate, side by side


def test_loop_breaker_table_on_one_map():
    text = _run("bench/loop_breaker.py", "--maps", "empty-32-32", "--episodes", "1", "--no-write")
    row = next(line for line in text.splitlines() if line.startswith("| empty-32-32"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 1 + 3 * 3
    greedy_override = cells[3]
    assert greedy_override == "0.0%"  # eval_epsilon 0: the breaker never acts
    assert all(0.0 <= float(c) <= 1.0 for c in (cells[1], cells[4], cells[7]))  # coverages


def test_gpu_check_runs_on_cpu_quick():
    text = _run("bench/gpu_check.py", "--quick", "--device", "cpu")
    assert "CPU and device trajectories equal" in text
    rows = [line.split() for line in text.splitlines()
            if line.strip().startswith("cpu") and "16x16" in line and "|" not in line]
    assert [r[2] for r in rows] == ["8", "64"]


def test_tie_signal_quick():
    import pytest

    from permqn.world import kernels

    if not kernels.AVAILABLE:
        pytest.skip("the rollouts are compiled by numba, which is not installed (or PERMQN_FUSED=0)")
    text = _run("bench/tie_signal.py", "--steps", "4", "permqn/data/models/cnn-guided.pt")
    ties = int(next(line for line in text.splitlines() if line.startswith("tie states:")).split()[-1])
    assert ties > 0
    line = next(line for line in text.splitlines() if line.startswith("a uniform pick"))
    assert 0.25 <= float(line.split()[-1]) <= 1.0
    student = next(line for line in text.splitlines() if line.startswith("permqn/data/models/cnn-guided.pt"))
    # the actor itself as the student: its greedy pick is what it just did, Warnsdorff's in most ties
    assert float(student.split()[-1]) > 0.5


def test_team_throughput_quick():
    text = _run("bench/team_throughput.py", "--quick", "--env", "--comm-range", "2")
    assert "settings: 16 robots" in text
    rows = [line.split() for line in text.splitlines() if line.startswith(("World", "TeamWorld", "TeamEnv"))]
    # World, World + outcome, K = 1, K = 4 (full and limited), fused on/off; TeamEnv x 2
    assert len(rows) == 2 * 2 + 2 * 2 + 2 + 2
    world = [r for r in rows if r[0] == "World"]
    assert [r[-1] for r in world if "outcome" in r] == ["1.00", "1.00"]  # the x-world reference
