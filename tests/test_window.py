"""The window scorer trained by ES (permqn.learners.window): features on hand-made maps, Warnsdorff's
rule as a point of the family, the simulator against the env, ES, the checkpoint and its CLI."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_script
from permqn.common import checkpoint
from permqn.planners.classical import WarnsdorffPolicy
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.common.maps import RandomMaps
from permqn.world import kernels
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed (or PERMQN_FUSED=0)")

ROOT = Path(__file__).resolve().parents[1]
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def _env(B, seed=3, **kw):
    return CoverageEnv(RandomMaps((12, 30), (12, 30), (0.0, 0.3)), batch_size=[B], seed=seed, budget_factor=3.0,
                       obs_crop=3, obs_scales=(1,), obs_global=False, include_known_map=True, **kw)


def test_weight_counts_and_indices():
    from permqn.learners import window

    assert window.block_size(1) == 3 * 2 * 3 + 1 == 19
    assert window.block_size(2) == 5 * 3 * 3 + 1 == 46
    assert window.n_weights(2, far=True) == 92
    # forward -2 (two rows behind), side 0: the first cell; class 1 (unknown) its first weight
    assert window.weight_index(2, -2, 0, 1) == 0
    assert window.weight_index(2, -2, 1, 1) == window.weight_index(2, -2, -1, 1) == 3  # mirrored
    assert window.weight_index(2, 2, 2, 3) == 44
    with pytest.raises(ValueError):
        window.weight_index(2, 0, 0, 0)  # blocked is the reference class


def test_window_classes_in_the_frame_of_the_move():
    from permqn.learners import window

    # 3 x 4 map:           row 0: unknown  free     obstacle unknown
    #                      row 1: visited  visited  free     unknown
    #                      row 2: unknown  free     unknown  unknown
    known = torch.tensor([[UNKNOWN, FREE, OBSTACLE, UNKNOWN],
                          [FREE, FREE, FREE, UNKNOWN],
                          [UNKNOWN, FREE, UNKNOWN, UNKNOWN]], dtype=torch.int8)
    visited = torch.zeros(3, 4, dtype=torch.bool)
    visited[1, 0] = visited[1, 1] = True
    B, U, V, F = window.BLOCKED, window.OPEN_UNKNOWN, window.SEEN_VISITED, window.OPEN_FREE
    # moving right from (1, 1) to (1, 2): forward is +col, left is -row (up on the map)
    cls = window.window_classes(known, visited, (1, 2), RIGHT, 1)
    # rows: forward -1 (col 1), 0 (col 2), +1 (col 3); columns: side -1 (row 2), 0 (row 1), +1 (row 0)
    assert cls.tolist() == [[F, V, F], [U, F, B], [U, U, U]]
    # moving up from (1, 1) to (0, 1): forward is -row, left is -col; the row off the map is blocked
    cls = window.window_classes(known, visited, (0, 1), UP, 1)
    assert cls.tolist() == [[F, V, V], [B, F, U], [B, B, B]]


def test_compiled_scores_equal_the_reference():
    from permqn.learners import window

    rng = torch.Generator().manual_seed(0)
    R = 2
    w = torch.randn(window.block_size(R), generator=rng, dtype=torch.float64)
    known = torch.randint(0, 3, (9, 9), generator=rng).to(torch.int8)
    visited = (torch.rand(9, 9, generator=rng) < 0.3) & (known != OBSTACLE)
    known[visited] = FREE
    for cell in [(4, 4), (0, 0), (8, 3)]:
        for move in range(4):
            fr, fc = [(-1, 0), (1, 0), (0, -1), (0, 1)][move]
            got = window.score_at(known.numpy(), visited.numpy(), cell[0], cell[1], fr, fc, 9, 9, w.numpy(), 0, R)
            want = window.window_score(window.window_classes(known, visited, cell, move, R), w, R)
            assert got == pytest.approx(want)


@pytest.mark.parametrize("B", [1, 16])
def test_warnsdorff_weights_make_the_warnsdorff_planner_local_choice(B):
    """Where an adjacent cell is open, the start of ES picks exactly what WarnsdorffPolicy picks."""
    from permqn.learners import window

    env = _env(B, seed=5)
    td = env.reset()
    planner, scorer = WarnsdorffPolicy(env), window.WindowPolicy(window.warnsdorff_weights(2), 2)
    checked = 0
    for _ in range(60):
        a_plan = planner(td.clone()).get("action")
        a_win = scorer(td.clone()).get("action")
        scorer.set_heading(a_plan.reshape(-1).numpy())  # the heading is the last move: the env runs the planner's
        known = td.get("known_map").reshape(B, *td.get("known_map").shape[-2:]).to(torch.int8).numpy()
        pos = td.get("position").reshape(B, 2).tolist()
        for b in range(B):
            H, W = known[b].shape
            local = planner.local_action(b, known[b].tobytes(), H, W, pos[b][0] * W + pos[b][1])
            if local is not None:
                assert int(a_win.reshape(-1)[b]) == local
                checked += 1
        td = env.step(td.set("action", a_plan))["next"]
    assert checked > 20 * B


@pytest.mark.parametrize("far", [False, True])
@pytest.mark.parametrize("B", [1, 12])
def test_simulator_equals_the_env(far, B):
    """What ES optimises is what eval.py runs: the simulator's episode lengths are the env's."""
    from permqn.learners import window

    g = torch.Generator().manual_seed(1)
    w = window.warnsdorff_weights(2, far) + 0.5 * torch.randn(window.n_weights(2, far), generator=g,
                                                               dtype=torch.float64)
    env = _env(B, seed=7)
    env.reset()
    state = window.WorldState(env.world)
    sim = window.simulate(state, w, 2) * state.n_free
    finals, _ = run_episodes(_env(B, seed=7), window.WindowPolicy(w, 2))
    assert sim.round().tolist() == [f["steps"] for f in finals]
    assert all(f["coverage"] == 1.0 for f in finals)


def test_simulator_on_a_corridor_by_hand():
    from permqn.learners import window

    # 1 x 7 corridor, the robot at cell 2 heading up. Warnsdorff: cells 1 and 3 both have one open
    # neighbour; neither is the heading, so action order takes left: 1, 0, then back right to 6:
    # 2 + 6 = 8 steps.
    env = CoverageEnv(np.zeros((1, 7), dtype=bool), batch_size=(1,), seed=0, start=(0, 2))
    env.reset()
    state = window.WorldState(env.world)
    assert (window.simulate(state, window.warnsdorff_weights(1), 1) * 7).round().tolist() == [8]
    # a weight that prefers a known free cell two cells ahead... none here; a heading weight only
    # and an initial heading of right: right first, 3..6 (4 steps) then back to 0 (6) = 10
    state.heading[:] = RIGHT
    w = torch.zeros(window.block_size(1), dtype=torch.float64)
    w[-1] = 1.0
    assert (window.simulate(state, w, 1) * 7).round().tolist() == [10]


@pytest.mark.slow
def test_evolve_improves_on_its_training_maps_and_is_seeded():
    from permqn.learners import window

    env = _env(32, seed=11)
    env.reset()
    state = window.WorldState(env.world)
    start = torch.zeros(window.block_size(1), dtype=torch.float64)  # action order: a poor start
    f0 = window.simulate(state, start, 1).mean()
    runs = [window.evolve(lambda g: state, start, 1, generations=15, population=8, sigma=0.5, lr=0.2, seed=4,
                          holdout=state, eval_every=5) for _ in range(2)]
    (w1, h1), (w2, h2) = runs
    assert torch.equal(w1, w2) and h1[-1]["holdout"] == h2[-1]["holdout"]  # one seed, one result
    assert [row["generation"] for row in h1] == [1, 5, 10, 15]
    assert h1[-1]["holdout"] < f0 - 0.02


def test_checkpoint_round_trip_and_malformed(tmp_path):
    from permqn.learners import checkpoint_policy, window
    from permqn.common.errors import InputError

    w = window.warnsdorff_weights(1, far=True)
    path = checkpoint.save(window.to_checkpoint(w, 1, {"seed": 0}, []), tmp_path / "w.pt")
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["kind"] == "window" and ckpt["far"] is True and torch.equal(ckpt["weights"], w)
    env_kwargs, make = checkpoint_policy(path)
    assert isinstance(make(None), window.WindowPolicy) and env_kwargs["obs_crop"] == 3
    bad = dict(ckpt, weights=torch.zeros(5, dtype=torch.float64))
    checkpoint.save(bad, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="malformed"):
        checkpoint_policy(tmp_path / "bad.pt")


@pytest.mark.slow
def test_train_window_cli_and_eval(tmp_path):
    out = tmp_path / "w.pt"
    r = subprocess.run([sys.executable, "scripts/train_window.py", "--radius", "1", "--generations", "3",
                        "--population", "2", "--robots", "8", "--holdout", "8", "--size", "10", "16", "--out", str(out),
                        "--run-dir", str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "gen    3" in r.stdout and out.exists() and list((tmp_path / "run" / "tensorboard").rglob("events*"))
    # the run's progress checkpoint holds the last logged weights: those of the output
    progress = torch.load(tmp_path / "run" / "window.pt", weights_only=True)
    assert torch.equal(progress["weights"], torch.load(out, weights_only=True)["weights"])
    rc, stdout, stderr = run_script("permqn.cli.eval", ["--policy", str(out), "--maps",
                                                        str(ROOT / "permqn/data/maps/empty-32-32.map"),
                                                        "--episodes", "1", "--seed", "0"])
    assert rc == 0, stderr[-2000:]
    assert "empty-32-32" in stdout and "1.000" in stdout
    # the run's curve and weights, read back by the two reading scripts
    fig = tmp_path / "curves.png"
    rc, stdout, stderr = run_script("scripts/plot_window_curves.py", [str(out), "--out", str(fig)])
    assert rc == 0, stderr[-2000:]
    history = torch.load(out, weights_only=True)["history"]
    curve = json.loads(fig.with_suffix(".json").read_text())
    assert fig.stat().st_size > 0 and [[h["generation"], h["ratio_to_start"]] for h in history] == next(iter(curve.values()))
    rc, stdout, stderr = run_script("scripts/window_weights.py", [str(out)])
    w = torch.load(out, weights_only=True)["weights"]
    assert rc == 0 and f"heading: {float(w[-1]):+.2f}" in stdout and "far moves" not in stdout
    for script, argv in (("scripts/train_window.py", ["--size", "10", "2"]),
                         ("scripts/train_window.py", ["--threads", "9999"]),
                         ("scripts/plot_window_curves.py", [str(ROOT / "permqn/data/models/cnn-guided.pt"), "--out",
                                                            str(tmp_path / "x.png")]),
                         ("scripts/window_weights.py", [str(ROOT / "permqn/data/models/cnn-guided.pt")])):
        rc, _, stderr = run_script(script, argv)
        assert rc == 2 and stderr.strip().count("\n") == 0 and stderr.startswith("error: "), (argv, stderr)
    assert not (tmp_path / "x.png").exists()


def test_window_teacher_uses_the_robots_heading(tmp_path):
    """The DAgger teacher of a window checkpoint reads the heading off the world (the last move made,
    whoever chose it): a heading-only scorer then keeps the robot's actual heading."""
    from permqn.learners import imitation, window

    w = torch.zeros(window.block_size(1), dtype=torch.float64)
    w[-1] = 1.0  # only the heading counts; ties: action order
    path = checkpoint.save(window.to_checkpoint(w, 1, {}, []), tmp_path / "h.pt")
    # an open 5 x 7 room: every neighbour stays open, so only the heading decides
    env = CoverageEnv(np.zeros((5, 7), dtype=bool), batch_size=(1,), seed=0, start=(2, 3), include_known_map=True,
                      obs_crop=3, obs_scales=(1,), obs_global=False)
    td = env.reset()
    teach = imitation.window_teacher(path)
    assert teach(env, td)[0].reshape(-1).nonzero().reshape(-1).tolist() == [UP]  # the reset's heading
    td = env.step(td.set("action", torch.tensor([RIGHT])))["next"]  # someone else moved right
    moves, flag = teach(env, td)
    # a teacher that kept its own last proposal (up) as the heading would say up again
    assert moves.reshape(-1).nonzero().reshape(-1).tolist() == [RIGHT] and not bool(flag.any())


@pytest.mark.slow
def test_selection_sets_script_prints_a_row_per_policy():
    rc, stdout, stderr = run_script("scripts/selection_sets.py", ["frontier", "--sets", "iid"])
    assert rc == 0, stderr[-2000:]
    row = next(line for line in stdout.splitlines() if line.startswith("| frontier"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 1 + 3 + 1 + 1 and all(1.0 <= float(c) < 3.0 for c in cells[1:])
