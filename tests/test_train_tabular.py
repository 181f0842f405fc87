"""Smoke tests of train.py in tabular mode (tiny overrides): real processes where the process is what
is tested (the first run, the kill), the command's entry point in this process elsewhere."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import torch
import pytest

from conftest import run_script

#: whole training runs: the slow tier
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env.random_height=8", "env.random_width=8", "env.budget_factor=1.0", "tabular.robots=2",
        "train.episodes=4", "replay.capacity=64", "replay.batch_size=4", "train.eval_every=2",
        "logging.image_every=2", "logging.progress=false"]


def _train(*args, process: bool = False):
    """``train.py ARGS``: a real process with ``process``, else the same entry point in this one
    (:func:`conftest.run_script`; the first run of each test is a process, the others need only
    the command's behaviour)."""
    if process:
        return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True, text=True,
                              cwd=ROOT, timeout=240)
    rc, stdout, stderr = run_script("permqn.cli.train", list(args))
    return SimpleNamespace(returncode=rc, stdout=stdout, stderr=stderr)


def test_run_outputs_resume_and_events(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    r = _train("--run-dir", str(full), *TINY, process=True)
    assert r.returncode == 0, r.stderr
    for name in ("config.yaml", "checkpoint.pt", "metrics.json"):
        assert (full / name).is_file()
    m = json.loads((full / "metrics.json").read_text())
    assert {"policy", "seed", "per_map", "aggregate"} <= set(m) and "coverage" in m["aggregate"]
    ck = torch.load(full / "checkpoint.pt", weights_only=True)
    assert ck["kind"] == "tabular" and ck["episodes"] == 4

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((full / "tensorboard").rglob("events.out.tfevents*"))
    assert events
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = acc.Tags()
    for tag in ("train/coverage", "train/steps", "train/epsilon", "train/buffer_size", "train/memory_size",
                "train/recalls", "train/r_coverage", "train/r_energy", "train/r_path", "eval/coverage"):
        assert tag in tags["scalars"], tag
    assert "images/coverage" in tags["images"]

    # stop after 2 episodes (one round of 2 robots), then resume: same as uninterrupted
    r = _train("--run-dir", str(part), *TINY, "train.stop_at=2")
    assert r.returncode == 0, r.stderr
    assert torch.load(part / "checkpoint.pt", weights_only=True)["episodes"] == 2
    r = _train("--resume", str(part), "train.stop_at=0")
    assert r.returncode == 0, r.stderr
    ck2 = torch.load(part / "checkpoint.pt", weights_only=True)
    assert torch.equal(ck2["q"], ck["q"])
    assert json.loads((part / "metrics.json").read_text())["aggregate"] == m["aggregate"]


def test_bad_config_key_exits_2_with_one_line(tmp_path):
    r = _train("--run-dir", str(tmp_path / "x"), "tabular.no_such_key=1")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "no_such_key" in r.stderr
    assert not (tmp_path / "x").exists()


def test_kill_mid_run_then_resume_finishes(tmp_path):
    """SIGKILL at an arbitrary moment leaves a loadable checkpoint (old or new, never half-written);
    ``--resume`` finishes the run; an incompatible override on resume is a one-line error."""
    import os
    import signal
    import time

    run = tmp_path / "run"
    args = [sys.executable, str(ROOT / "train.py"), "--run-dir", str(run), *TINY,
            "train.episodes=60", "train.checkpoint_every=2", "train.eval_every=0", "logging.image_every=0"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 180
        while not (run / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        time.sleep(0.5)  # mid-run, somewhere between two checkpoint writes (or inside one)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    assert 0 < ck["episodes"] < 60
    assert not (run / "metrics.json").exists()

    r = _train("--resume", str(run), "env.sensor_range=2")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: env.sensor_range: cannot change on --resume")
    assert torch.equal(torch.load(run / "checkpoint.pt", weights_only=True)["q"], ck["q"])  # untouched

    r = _train("--resume", str(run), "logging.progress=false")
    assert r.returncode == 0, r.stderr
    assert torch.load(run / "checkpoint.pt", weights_only=True)["episodes"] == 60
    m = json.loads((run / "metrics.json").read_text())
    assert m["training"]["episodes"] == 60
    assert "next:" in r.stdout and "permqn-eval --policy" in r.stdout
