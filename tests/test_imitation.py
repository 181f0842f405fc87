"""The known-map teacher and DAgger pretraining (permqn.learners.imitation)."""

import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import run_script
from permqn.learners import imitation
from permqn.envs.coverage import CoverageEnv

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, argv: list) -> SimpleNamespace:
    """``script ARGV`` in this process (:func:`conftest.run_script`), as ``subprocess.run`` reports it."""
    rc, stdout, stderr = run_script(script, argv)
    return SimpleNamespace(returncode=rc, stdout=stdout, stderr=stderr)


def test_teacher_walks_the_true_map_to_the_nearest_unvisited_cell():
    # 3 x 4, a wall at (0, 1) and (1, 1): from (0, 0) the robot knows nothing, but the teacher sees
    # the true map: the nearest unvisited cell is (1, 0), one move down.
    grid = np.zeros((3, 4), dtype=bool)
    grid[0:2, 1] = True
    env = CoverageEnv(grid, batch_size=[1], start=(0, 0))
    env.reset()
    assert imitation.teacher_moves(env.world).tolist() == [[False, True, False, False]]
    # With (1, 0) visited too, the nearest unvisited cell is (2, 0), two moves away, still down first.
    env.world.visited[0, 1, 0] = True
    assert imitation.teacher_moves(env.world).tolist() == [[False, True, False, False]]
    # Everything visited: no move is taught.
    env.world.visited[0] = env.world.coverable[0]
    assert imitation.teacher_moves(env.world).tolist() == [[False, False, False, False]]


def test_teacher_gives_every_first_move_of_a_shortest_path():
    # Open 3 x 3, robot in the centre, only the corner (0, 0) unvisited: up and left both start a
    # shortest path (length 2).
    env = CoverageEnv(np.zeros((3, 3), dtype=bool), batch_size=[1], start=(1, 1))
    env.reset()
    env.world.visited[0] = True
    env.world.visited[0, 0, 0] = False
    assert imitation.teacher_moves(env.world).tolist() == [[True, False, True, False]]


def test_set_nll_by_hand():
    q = torch.zeros(2, 4)
    moves = torch.tensor([[True, True, False, False], [False, False, False, False]])
    # Row 0: -log(1/4 + 1/4) = log 2; row 1 (no teacher move) is left out of the mean.
    assert math.isclose(float(imitation.set_nll(q, moves)), math.log(2), rel_tol=1e-6)
    q = torch.tensor([[math.log(3), 0.0, 0.0, 0.0]])
    assert math.isclose(float(imitation.set_nll(q, torch.tensor([[True, False, False, False]]))),
                        -math.log(3 / 6), rel_tol=1e-6)



def test_cost_regression_by_hand():
    """Only the labelled moves count, q and costs both centred over them, costs in tens of steps:
    q = [1, 3] against costs [-5, +5] (centred q [-1, 1], targets [0.5, -0.5]): (1.5^2 + 1.5^2) = 4.5."""
    nan = float("nan")
    q = torch.tensor([[1.0, 3.0, 7.0, -2.0], [0.0, 0.0, 0.0, 0.0]])
    costs = torch.tensor([[-5.0, 5.0, nan, nan], [nan, nan, nan, nan]])
    assert math.isclose(float(imitation.cost_regression(q, costs)), 4.5, rel_tol=1e-6)
    # a q that orders the moves as the costs do, at the costs' scale, fits exactly
    assert float(imitation.cost_regression(torch.tensor([[10.5, 9.5, 0.0, 0.0]]), costs[:1])) < 1e-10
    assert float(imitation.cost_regression(q[1:], costs[1:])) == 0.0

@pytest.mark.slow
def test_tiny_dagger_run_writes_a_checkpoint_eval_loads(tmp_path):
    out = tmp_path / "student.pt"
    cmd = [sys.executable, "scripts/train_imitation.py", "--iterations", "2", "--steps", "6", "--out", str(out),
           "env.batch_size=4", "env.random_height=[8,12]", "env.random_width=[8,12]"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)  # the one real process
    assert run.returncode == 0, run.stderr
    assert "iteration 1: beta 0.500, 48 samples" in run.stderr
    from permqn.common import checkpoint

    ckpt = checkpoint.load(out)
    assert ckpt["kind"] == "dqn" and len(ckpt["imitation"]) == 2
    assert ckpt["config"]["memory"]["enabled"] is False and ckpt["config"]["dqn"]["eval_epsilon"] == 0
    ev = _run("permqn.cli.eval", ["--policy", str(out), "--random", "10", "10", "0.1", "1", "--episodes", "1"])
    assert ev.returncode == 0, ev.stderr
    assert "(mean over maps)" in ev.stdout


def test_bad_arguments_are_one_line_errors(tmp_path):
    run = _run("scripts/train_imitation.py", ["--steps", "0", "--out", str(tmp_path / "x.pt")])
    assert run.returncode == 2 and run.stderr.strip() == "error: --steps: must be >= 1, got 0"
    assert not (tmp_path / "x.pt").exists()


def test_planner_teacher_gives_the_planners_move_one_hot():
    import numpy as np

    from permqn.learners.imitation import planner_teacher
    from permqn.planners import make_baseline
    from permqn.envs.coverage import CoverageEnv

    grid = np.zeros((6, 6), dtype=bool)
    grid[2, 1:5] = True
    env = CoverageEnv(grid, batch_size=[3], seed=0, include_known_map=True)
    ref_env = CoverageEnv(grid, batch_size=[3], seed=0, include_known_map=True)
    teach, ref = planner_teacher("warnsdorff"), make_baseline("warnsdorff", ref_env)
    td, td_ref = env.reset(), ref_env.reset()
    for _ in range(12):
        moves, shielded = teach(env, td)
        a = ref(td_ref)["action"]
        assert moves.sum(-1).tolist() == [1, 1, 1] and moves.long().argmax(-1).tolist() == a.tolist()
        assert not shielded.any()  # no shield, nothing flagged
        td = env.fast_step(a, reward=False)
        td_ref = ref_env.fast_step(a, reward=False)


@pytest.mark.parametrize("batch", [1, 2])
def test_safe_planner_teacher_turns_home_and_docks(batch):
    """The mission teacher (a planner + the safe-return shield): on a corridor with a battery for
    about half of it, it turns home in time, docks (action 4, one-hot over five actions) and is
    never stranded (the planner bumps the walls to sense them, so a battery of 24 covers 6 cells)."""

    from permqn.learners.imitation import planner_teacher
    from permqn.envs.coverage import CoverageEnv

    grid = np.ones((3, 24), dtype=bool)
    grid[1, :] = False
    env = CoverageEnv(grid, batch_size=[batch], start=(1, 0), energy_budget=24, return_to_base=True, dock=True,
                      include_known_map=True, obs_home_guide=True, seed=0)
    teach = planner_teacher("warnsdorff", safe_margin=2)
    td, docked, shielded = env.reset(), None, []
    for t in range(200):
        moves, shield = teach(env, td)
        assert moves.shape == (batch, 5) and moves.sum(-1).tolist() == [1] * batch
        shielded.append(bool(shield.all()))
        a = moves.long().argmax(-1)
        td = env.fast_step(a, reward=False)
        assert not td["stranded"].any()
        if bool(td["done"].all()):
            docked = a
            break
    assert docked is not None and docked.tolist() == [4] * batch
    turn = shielded.index(True)  # the shield's steps: from the turn home to the dock, none before
    assert turn > 0 and all(shielded[turn:]) and not any(shielded[:turn])
    assert td["at_base"].all() and (td["coverage"] < 1).all() and (td["coverage"] > 0.2).all()


@pytest.mark.parametrize("args, message", [
    (["--focus", "0.5"], "error: --focus: needs --safe-return (it over-samples the shield's steps)"),
    (["--safe-return", "2"], "error: --safe-return: needs a planner teacher (--teacher warnsdorff, ...)"),
    (["--teacher", "warnsdorff", "--safe-return", "2", "--focus", "1.5"], "error: --focus: must be in [0, 1), got 1.5"),
    (["--monotone-spare"], "error: --monotone-spare: needs --safe-return (it redraws the spare energy of the shield's steps)"),
])

def test_mission_teacher_arguments_are_one_line_errors(tmp_path, args, message):
    run = _run("scripts/train_imitation.py", [*args, "--out", str(tmp_path / "x.pt")])
    assert run.returncode == 2 and run.stderr.strip() == message
    assert not (tmp_path / "x.pt").exists()


def test_redraw_spare_is_monotone_in_the_teachers_choice():
    """monotone_spare: a shielded sample's spare plane only goes down, another one's only up; the plane
    stays constant; the other channels are untouched."""
    from permqn.learners.imitation import _redraw_spare

    gen = torch.Generator().manual_seed(0)
    x = torch.full((400, 3, 5, 5), 100, dtype=torch.uint8)
    x[:, 0] = 7
    flagged = torch.arange(400) % 2 == 0
    y = _redraw_spare(x.clone(), flagged, 1, gen)
    v = y[:, 1, 0, 0].long()
    assert (y[:, 1] == y[:, 1, :1, :1]).all() and (y[:, [0, 2]] == x[:, [0, 2]]).all()
    assert (v[flagged] <= 100).all() and (v[~flagged] >= 100).all()
    assert (v[flagged] < 100).any() and (v[~flagged] > 100).any() and (v == 100).sum() >= 150  # half kept


def test_monotone_spare_needs_the_home_spare_plane(tmp_path):
    run = _run("scripts/train_imitation.py", ["--config", "configs/dqn-guided.yaml", "--teacher", "warnsdorff",
                                              "--safe-return", "2", "--monotone-spare",
                                              "--out", str(tmp_path / "x.pt")])
    assert run.returncode == 2 and run.stderr.strip().endswith(
        "--monotone-spare needs env.obs_home_guide: true (the home_spare plane)")
    assert len(run.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.pt").exists()


@pytest.mark.slow
@pytest.mark.parametrize("extra", [[], ["--rollout-samples", "2", "--rollout-margin", "1"]])
def test_tiny_rollout_teacher_run(tmp_path, extra):
    """``--teacher rollout`` end to end on the guided config (tiny): it trains and writes a checkpoint."""
    out = tmp_path / "student.pt"
    cmd = [sys.executable, "scripts/train_imitation.py", "--config", "configs/dqn-guided.yaml", "--teacher", "rollout",
           *extra, "--iterations", "1", "--steps", "5", "--out", str(out),
           "env.batch_size=4", "env.random_height=[8,12]", "env.random_width=[8,12]"]
    run = _run("scripts/train_imitation.py", cmd[2:])
    assert run.returncode == 0, run.stderr
    assert "iteration 0: beta 1.000, 20 samples" in run.stderr
    from permqn.common import checkpoint

    assert checkpoint.load(out)["kind"] == "dqn"


@pytest.mark.slow
def test_tiny_window_teacher_run(tmp_path):
    """``--teacher window`` end to end: DAgger of the shipped ES window scorer by the guided CNN (tiny)."""
    out = tmp_path / "student.pt"
    cmd = [sys.executable, "scripts/train_imitation.py", "--config", "configs/dqn-guided.yaml", "--teacher", "window",
           "--teacher-checkpoint", "permqn/data/models/window-es.pt", "--iterations", "1", "--steps", "5", "--out", str(out),
           "env.batch_size=4", "env.random_height=[8,12]", "env.random_width=[8,12]"]
    run = _run("scripts/train_imitation.py", cmd[2:])
    assert run.returncode == 0, run.stderr
    from permqn.common import checkpoint

    ckpt = checkpoint.load(out)
    assert ckpt["kind"] == "dqn" and ckpt["teacher"] == "permqn/data/models/window-es.pt"


@pytest.mark.parametrize("args", [["--teacher", "window"], ["--teacher-checkpoint", "permqn/data/models/window-es.pt"],
                                  ["--teacher", "window", "--teacher-checkpoint", "permqn/data/models/cnn-guided.pt"]])
def test_window_teacher_arguments(tmp_path, args):
    run = _run("scripts/train_imitation.py", [*args, "--out", str(tmp_path / "x.pt")])
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.pt").exists()
    assert "teacher" in run.stderr
