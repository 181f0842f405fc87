"""The learned team explorer (permqn.learners.team_window): its far-target rule by hand, its
episodes in the team env, its checkpoint, and eval.py with a team model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("numba")

from permqn.common import checkpoint  # noqa: E402
from permqn.common.errors import InputError  # noqa: E402
from permqn.envs.team import TeamEnv  # noqa: E402
from permqn.evaluation.team_episodes import run_team_episodes  # noqa: E402
from permqn.learners import team_window as tw  # noqa: E402
from permqn.learners import window  # noqa: E402
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED  # noqa: E402

ZERO_TEAM = (0.1, 0.0, 16.0, 0.0, 8.0, 0.0, 4.0, 0.0)  # no mate terms: each robot takes the nearest open cell


def corridor(n: int = 9) -> np.ndarray:
    """A 3 x n corridor: row 1 visited, rows 0 and 2 obstacles, both ends (columns 0 and n-1) unknown."""
    codes = np.full((3, n), OBSTACLE, dtype=np.int8)
    codes[1, :] = VISITED
    codes[1, 0] = codes[1, n - 1] = UNKNOWN
    return codes


def test_far_target_nearest_open_cell_without_mates():
    codes = corridor()
    # robot at column 3: the unknown end at column 0 is 3 away, the one at 8 is 5 away
    assert tw.far_target(codes, [[1, 3]], 0, [-1], ZERO_TEAM) == 1 * 9 + 0


def test_far_target_leaves_a_mates_target_to_it():
    codes = corridor()
    pos = [[1, 3], [1, 5]]
    # the mate (robot 1) goes for column 0: with target_weight 1 and radius 16 the near end costs
    # 1 * (1 - 0/16) = 1 in utility, more than the 0.1 * 2 extra cells to the far end
    params = (0.1, 1.0, 16.0, 0.0, 8.0, 0.0, 4.0, 0.0)
    assert tw.far_target(codes, pos, 0, [-1, 1 * 9 + 0], params) == 1 * 9 + 8
    # a high cost per cell keeps it at the near end (-0.3 - 1 > -0.5 - 0 fails; beta 1: -3 - 1 > -5)
    assert tw.far_target(codes, pos, 0, [-1, 1 * 9 + 0], (1.0, 1.0, 16.0, 0.0, 8.0, 0.0, 4.0, 0.0)) == 9
    # an out robot's target does not count
    assert tw.far_target(codes, pos, 0, [-1, 9], params, out=[False, True]) == 9


def test_far_target_mate_positions():
    codes = corridor(11)
    # robot 0 at column 4 (ends 4 and 6 away), mate standing at column 2: mate_weight pushes it right
    params = (0.1, 0.0, 16.0, 1.0, 8.0, 0.0, 4.0, 0.0)
    assert tw.far_target(codes, [[1, 4], [1, 2]], 0, [-1, -1], params) == 1 * 11 + 10
    assert tw.far_target(codes, [[1, 4], [1, 2]], 0, [-1, -1], ZERO_TEAM) == 1 * 11 + 0


def test_far_target_leaves_a_cell_a_mate_is_nearer_to():
    """MinPos's term: the mate at column 2 is 2 cells from the left end, robot 0 (column 4) is 4
    from it and 6 from the right end, which no mate is nearer to."""
    codes = corridor(11)
    pos = [[1, 4], [1, 2]]
    # nearer_weight 1: left costs 0.4 + 1, right 0.6
    assert tw.far_target(codes, pos, 0, [-1, -1], ZERO_TEAM + (1.0, 0.0)) == 1 * 11 + 10
    # nearer_weight 0.1: left 0.4 + 0.1 = 0.5 < 0.6, still the left end
    assert tw.far_target(codes, pos, 0, [-1, -1], ZERO_TEAM + (0.1, 0.0)) == 1 * 11 + 0
    # lead_weight 0.2: left 0.4 + 0.2 * (4 - 2) = 0.8 > 0.6; lead_weight 0.05: 0.5 < 0.6
    assert tw.far_target(codes, pos, 0, [-1, -1], ZERO_TEAM + (0.0, 0.2)) == 1 * 11 + 10
    assert tw.far_target(codes, pos, 0, [-1, -1], ZERO_TEAM + (0.0, 0.05)) == 1 * 11 + 0
    # an out mate, or one walled off from the cell, is nearer to nothing
    assert tw.far_target(codes, pos, 0, [-1, -1], ZERO_TEAM + (1.0, 0.0), out=[False, True]) == 1 * 11 + 0
    # by path, not by sight: a mate in a parallel corridor (row 3, column 1) next to the left end but
    # walled off from it is nearer to nothing of robot 0's corridor
    two = np.full((5, 11), OBSTACLE, dtype=np.int8)
    two[1:2] = corridor(11)[1:2]
    two[3, :] = VISITED
    assert tw.far_target(two, [[1, 4], [3, 1]], 0, [-1, -1], ZERO_TEAM + (1.0, 0.0)) == 1 * 11 + 0


def test_far_target_nothing_to_cover():
    codes = np.full((3, 3), VISITED, dtype=np.int8)
    assert tw.far_target(codes, [[1, 1]], 0, [-1], ZERO_TEAM) == -1


def test_check_params_names_the_length():
    with pytest.raises(ValueError, match="10 entries"):
        tw.check_params([0.1, 1.0])


def test_check_params_reads_an_older_model_with_the_nearer_terms_off():
    p = tw.check_params(ZERO_TEAM)
    assert p.shape == (len(tw.PARAM_NAMES),) and p[tw.OLD_PARAMS:].tolist() == [0.0, 0.0]
    assert p[:tw.OLD_PARAMS].tolist() == list(ZERO_TEAM)


def _policy(params=tw.START_PARAMS):
    return tw.TeamWindowPolicy(window.warnsdorff_weights(2), 2, params)


@pytest.mark.parametrize("robots", [1, 2, 4])
@pytest.mark.parametrize("teams", [1, 3])
def test_episodes_cover_the_map_and_are_repeatable(robots, teams):
    def run():
        env = TeamEnv("permqn/data/maps/random-32-32-20.map", robots=robots, batch_size=(teams,), seed=3,
                      include_known_map=True, obs_crop=3)
        eps, _ = run_team_episodes(env, _policy())
        return eps

    a, b = run(), run()
    assert all(e["coverage"] == 1.0 for e in a)
    assert [e["makespan"] for e in a] == [e["makespan"] for e in b]


def test_local_move_is_the_window_scorers_choice():
    """A robot with open neighbours takes the window scorer's choice (no mate near: no local term)."""
    env = TeamEnv("permqn/data/maps/random-32-32-10.map", robots=1, batch_size=(4,), seed=1, include_known_map=True,
                  obs_crop=3)
    w = window.warnsdorff_weights(2)
    team, single = tw.TeamWindowPolicy(w, 2, tw.START_PARAMS), window.WindowPolicy(w, 2)
    td = env.reset()
    checked = 0
    for _ in range(60):
        team(td)
        flat = td["agents"].reshape(-1).select("known_map", "position", "step_count").clone()
        known = flat["known_map"]
        pos = flat["position"]
        has_open = []
        for b in range(known.shape[0]):
            r, c = pos[b].tolist()
            nbrs = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
            has_open.append(any(0 <= i < known.shape[1] and 0 <= j < known.shape[2]
                                and int(known[b, i, j]) in (UNKNOWN, FREE) for i, j in nbrs))
        single.set_heading(env.world.heading.numpy())
        expect = single(flat)["action"]
        got = td["agents", "action"].reshape(-1)
        for b, ok in enumerate(has_open):
            if ok:
                assert int(got[b]) == int(expect[b])
                checked += 1
        td = env.fast_step(td["agents", "action"], observation=False)
    assert checked > 100


def test_makespan_ratios_match_the_team_evaluation():
    env = TeamEnv("permqn/data/maps/random-32-32-10.map", robots=3, batch_size=(2,), seed=5, include_known_map=True,
                  obs_crop=3)
    ratios = tw.makespan_ratios(env, _policy(), seed=5)
    env.set_seed(5)
    eps, _ = run_team_episodes(env, _policy())
    assert np.allclose(ratios, [e["makespan_ratio"] for e in eps])


def test_checkpoint_round_trip(tmp_path):
    ck = tw.to_checkpoint(window.warnsdorff_weights(2), 2, tw.START_PARAMS, {"seed": 0}, [])
    path = tmp_path / "team.pt"
    checkpoint.save(ck, path)
    loaded = checkpoint.read_checkpoint(path)
    make = tw.policy_from_checkpoint(loaded, path)
    env = TeamEnv("permqn/data/maps/empty-32-32.map", robots=2, seed=0, include_known_map=True, obs_crop=3)
    policy = make(env)
    assert policy.shared is True and np.allclose(policy.params, tw.START_PARAMS)
    bad = dict(ck, params=torch.zeros(3))
    with pytest.raises(InputError, match="malformed"):
        tw.policy_from_checkpoint(bad, path)


def test_share_scale_by_hand():
    codes = torch.full((2, 10, 10), UNKNOWN, dtype=torch.int8)
    codes[1, :, 5:] = OBSTACLE  # half the grid off the map: area 50
    got = tw.share_scale(codes, 2)
    assert np.allclose(got, [np.sqrt(100 / 2) / tw.SHARE_REF, np.sqrt(50 / 2) / tw.SHARE_REF])


@pytest.mark.parametrize("robots", [2, 4])
def test_share_units_are_cells_scaled_by_the_share(robots):
    """A policy in ``share`` units makes the moves of a ``cells`` policy whose radii are multiplied
    by the team's share L and beta and lead_weight divided by it (L from the known map at the
    episode's start)."""
    params = np.array(tw.START_PARAMS) * np.array([1.0, 2.0, 1.0, 50.0, 1.0, 30.0, 1.0, 1.0, 100.0, 100.0])

    def actions(policy):
        env = TeamEnv("permqn/data/maps/random-64-64-20.map", robots=robots, batch_size=(2,), seed=4,
                      include_known_map=True, obs_crop=3)
        td, out = env.reset(), []
        for _ in range(200):
            policy(td)
            out.append(td["agents", "action"].clone())
            td = env.fast_step(td["agents", "action"], observation=False)
        return torch.stack(out), env

    w = window.warnsdorff_weights(2)
    shared, env = actions(tw.TeamWindowPolicy(w, 2, params, units="share"))
    env.set_seed(4)
    L = float(tw.share_scale(env.reset()["agents", "known_map"][:1, 0], robots)[0])
    scaled = params.copy()
    scaled[list(tw.PER_CELL)] /= L
    scaled[list(tw.SCALED_RADII)] *= L
    cells, _ = actions(tw.TeamWindowPolicy(w, 2, scaled, units="cells"))
    assert L != pytest.approx(1.0)
    assert torch.equal(shared, cells)
    plain, _ = actions(tw.TeamWindowPolicy(w, 2, params, units="cells"))
    assert not torch.equal(shared, plain)


def test_checkpoint_units(tmp_path):
    path = tmp_path / "team.pt"
    ck = tw.to_checkpoint(window.warnsdorff_weights(2), 2, tw.START_PARAMS, {}, [], units="share")
    env = TeamEnv("permqn/data/maps/empty-32-32.map", robots=2, seed=0, include_known_map=True, obs_crop=3)
    assert tw.policy_from_checkpoint(ck, path)(env).units == "share"
    old = {k: v for k, v in ck.items() if k != "units"}  # a checkpoint from before units: cells
    assert tw.policy_from_checkpoint(old, path)(env).units == "cells"
    with pytest.raises(InputError, match="units"):
        tw.policy_from_checkpoint(dict(ck, units="metres"), path)
    with pytest.raises(ValueError, match="units"):
        tw.TeamWindowPolicy(window.warnsdorff_weights(2), 2, tw.START_PARAMS, units="metres")


def _moves(policy, robots, steps=150):
    env = TeamEnv("permqn/data/maps/random-64-64-20.map", robots=robots, batch_size=(2,), seed=5,
                  include_known_map=True, obs_crop=3)
    td, out = env.reset(), []
    for _ in range(steps):
        policy(td)
        out.append(td["agents", "action"].clone())
        td = env.fast_step(td["agents", "action"], observation=False)
    return torch.stack(out)


@pytest.mark.parametrize("robots", [2, 3, 4, 6])
def test_rows_by_team_size_pick_the_largest_min_robots_at_most_k(robots):
    """A team of K robots moves exactly as a one-row policy with the weights of the row whose
    min_robots is the largest at most K (the base weights below every row)."""
    w = window.warnsdorff_weights(2)
    base = np.array(tw.START_PARAMS)
    three = base * np.array([1.0, 2.0, 1.0, 50.0, 1.0, 30.0, 1.0, 1.0, 300.0, 1.0])
    six = base * np.array([2.0, 0.5, 2.0, 1.0, 0.5, 1.0, 2.0, 1.0, 1.0, 200.0])
    rows = [(6, six, "share"), (3, three, "cells")]  # unsorted on purpose
    policy = tw.TeamWindowPolicy(w, 2, base, by_robots=rows)
    params, units = policy.row(robots)
    want = {2: (base, "cells"), 3: (three, "cells"), 4: (three, "cells"), 6: (six, "share")}[robots]
    assert np.array_equal(params, want[0]) and units == want[1]
    got = _moves(policy, robots)
    assert torch.equal(got, _moves(tw.TeamWindowPolicy(w, 2, want[0], units=want[1]), robots))
    if robots >= 3:
        assert not torch.equal(got, _moves(tw.TeamWindowPolicy(w, 2, base), robots))


def test_select_row_by_hand():
    base, big = np.array(tw.START_PARAMS), np.array(tw.START_PARAMS) * 3
    rows = tw.check_rows([(12, big, "share")])
    p, u = tw.select_row(base, "cells", rows, 11)
    assert np.array_equal(p, base) and u == "cells"
    p, u = tw.select_row(base, "cells", rows, 12)
    assert np.array_equal(p, big) and u == "share"
    assert tw.select_row(base, "cells", (), 64)[1] == "cells"


def test_rows_errors_and_checkpoint_round_trip(tmp_path):
    w = window.warnsdorff_weights(2)
    with pytest.raises(ValueError, match="min_robots must be >= 2"):
        tw.TeamWindowPolicy(w, 2, tw.START_PARAMS, by_robots=[(1, tw.START_PARAMS, "cells")])
    with pytest.raises(ValueError, match="each min_robots once"):
        tw.check_rows([(4, tw.START_PARAMS, "cells"), (4, tw.START_PARAMS, "share")])
    with pytest.raises(ValueError, match="10 entries"):
        tw.check_rows([(4, [1.0], "cells")])
    ck = tw.to_checkpoint(w, 2, tw.START_PARAMS, {}, [])
    large = np.array(tw.START_PARAMS) * 2
    ck8 = tw.with_rows(tw.with_rows(ck, large, "share", 8), large * 2, "cells", 16)
    assert [r["min_robots"] for r in ck8["by_robots"]] == [8, 16]
    path = tmp_path / "rows.pt"
    checkpoint.save(ck8, path)
    env = TeamEnv("permqn/data/maps/empty-32-32.map", robots=2, seed=0, include_known_map=True, obs_crop=3)
    policy = tw.policy_from_checkpoint(torch.load(path, weights_only=True), path)(env)
    assert policy.row(4)[1] == "cells" and np.array_equal(policy.row(4)[0], tw.START_PARAMS)
    assert policy.row(8)[1] == "share" and np.array_equal(policy.row(12)[0], large)
    assert np.array_equal(policy.row(64)[0], large * 2)
    # a row from 8 up replaces every row from 8 (the 16 row too), smaller teams keep theirs
    again = tw.with_rows(ck8, large * 3, "cells", 8)
    assert [r["min_robots"] for r in again["by_robots"]] == [8]
    with pytest.raises(InputError, match="malformed"):
        tw.policy_from_checkpoint(dict(ck, by_robots=[{"min_robots": 0, "params": large}]), path)


@pytest.mark.parametrize("robots,sides", [(4, (24, 64)), (16, (48, 128)), (1, (12, 32))])
def test_grown_maps_keep_the_share_per_robot(robots, sides):
    from permqn.common.maps import RandomMaps
    from permqn.learners.team_train import grown

    g = grown(RandomMaps((24, 64), (24, 64), (0.0, 0.3), style="mixed"), robots)
    assert g.height_range == sides and g.width_range == sides
    assert g.density_range == (0.0, 0.3) and g.style == "mixed"


TINY_TEAM = ["--config", "team-es", "team.generations=2", "team.teams=2", "team.holdout_teams=2", "team.population=1",
             "team.robots=[2, 3]", "env.random_height=[8, 12]", "env.random_width=[8, 12]", "team.eval_every=1",
             "team.random_samples=2", "logging.tensorboard=false"]


def test_train_team_tiny_run_then_eval(tmp_path):
    import json

    from conftest import run_script

    run = tmp_path / "run"
    rc, out, err = run_script("permqn.cli.train", ["--run-dir", str(run)] + TINY_TEAM)
    assert rc == 0, err
    assert "makespan_ratio" in out and "--robots 4" in out
    metrics = json.loads((run / "metrics.json").read_text())
    assert [row["robots"] for row in metrics["per_map"]] == [2, 3]
    assert metrics["aggregate"]["coverage"] == 1.0
    assert set(metrics["training"]["params"]) == set(tw.PARAM_NAMES)
    ck = checkpoint.read_checkpoint(run / "checkpoint.pt")
    assert ck["kind"] == "team-window" and len(ck["history"]) == 2
    rc, out, err = run_script("permqn.cli.eval", ["--policy", str(run / "checkpoint.pt"), "--robots", "2", "--random",
                                                  "10", "10", "0.1", "1", "--json", str(tmp_path / "e.json")])
    assert rc == 0, err
    assert json.loads((tmp_path / "e.json").read_text())["robots"] == 2
    # a team model is not a single-robot policy, and a single-robot model is not a team
    from permqn.learners import checkpoint_policy, team_checkpoint_policy

    with pytest.raises(InputError, match="--robots"):
        checkpoint_policy(run / "checkpoint.pt")
    with pytest.raises(InputError, match="drives one robot"):
        team_checkpoint_policy("permqn/data/models/window-es.pt")


def test_train_team_extend_keeps_the_base_for_small_teams(tmp_path):
    """``team.extend``: the checkpoint holds the extended model's weights for teams below
    ``extend_from`` and the run's from there up."""
    from conftest import run_script

    run = tmp_path / "run"
    rc, out, err = run_script("permqn.cli.train", ["--run-dir", str(run)] + TINY_TEAM
                              + ["team.extend=team-es", "team.extend_from=3", "team.units=share",
                                 "team.random_samples=0", "team.lr=0.1"])
    assert rc == 0, err
    ck, base = checkpoint.read_checkpoint(run / "checkpoint.pt"), checkpoint.read_checkpoint("permqn/data/models/team-es.pt")
    assert torch.equal(ck["params"], base["params"]) and ck.get("units", "cells") == base.get("units", "cells")
    assert torch.equal(ck["weights"], base["weights"]) and ck["history"] == base["history"]
    (row,) = ck["by_robots"]
    assert row["min_robots"] == 3 and row["units"] == "share"
    # the search started from the extended model's weights: two Adam steps of lr 0.1 in log space
    # move each weight by at most a factor exp(0.2) (START_PARAMS are orders of magnitude away; a
    # term the extended model has off starts from START_PARAMS)
    p0 = tw.check_params(base["params"])
    p0 = np.where(p0 > 0, p0, tw.START_PARAMS)
    moved = np.abs(np.log(row["params"].numpy()) - np.log(p0))
    assert moved.max() <= 0.2 + 1e-6 and moved.max() > 0
    assert ck["extend_train"]["extend_from"] == 3 and len(ck["extend_history"]) == 2
    rc, out, err = run_script("permqn.cli.train", ["--run-dir", str(tmp_path / "bad")] + TINY_TEAM
                              + ["team.extend=team-es", "team.learn_window=true"])
    assert rc == 2 and "team.learn_window" in err


@pytest.mark.parametrize("override,key", [
    ("team.robots=[0]", "team.robots"),
    ("team.robots=[65]", "team.robots"),
    ("team.sigma=0", "team.sigma"),
    ("env.map=permqn/data/maps/empty-32-32.map", "env.map"),
    ("team.init_from=nothing", "team.init_from"),
    ("env.budget_factor=[1.0, 2.0]", "env.budget_factor"),
    ("team.extend=nothing", "team.extend"),
    (("team.extend=team-es", "team.extend_from=1"), "team.extend_from"),
])
def test_team_config_errors_name_the_key(override, key):
    from conftest import run_script

    rc, out, err = run_script("permqn.cli.train", TINY_TEAM + ([override] if isinstance(override, str) else list(override)))
    assert rc == 2 and key in err and "Traceback" not in err


def test_log_coordinates_round_trip_and_need_positive_weights():
    theta = tw.encode(tw.START_PARAMS)
    assert np.allclose(tw.decode(theta), tw.START_PARAMS)
    with pytest.raises(ValueError, match="> 0"):
        tw.encode(ZERO_TEAM)


def test_crowd_radius_below_one_never_triggers():
    """START_PARAMS's crowd_radius (0.5) is off: the same moves as crowd_radius 0 on a whole episode."""
    def makespans(crowd):
        env = TeamEnv("permqn/data/maps/random-32-32-10.map", robots=4, batch_size=(2,), seed=2,
                      include_known_map=True, obs_crop=3)
        params = list(tw.START_PARAMS[:7]) + [crowd]
        return tw.makespan_ratios(env, _policy(params), seed=2)

    assert np.array_equal(makespans(0.5), makespans(0.0))
    assert not np.array_equal(makespans(0.5), makespans(4.0))


def test_team_validate_one_team_size_and_its_errors():
    """``scripts/team_validate.py --robots 16 --no-start`` scores only the K = 16 sets of the given
    model; a team size no set has, or no team, is a one-line error naming the option."""
    from conftest import run_script

    rc, out, err = run_script("scripts/team_validate.py", ["--robots", "16", "--no-start", "--teams", "4"])
    assert rc == 0, err
    head, row = out.strip().splitlines()
    assert head.split() == ["weights", "iid", "K=16", "mixed-L", "K=16", "mean"]
    assert row.split()[0] == "team-es" and all(float(v) >= 0.9 for v in row.split()[1:])
    for argv, option in ((["--robots", "3"], "--robots"), (["--teams", "0"], "--teams")):
        rc, out, err = run_script("scripts/team_validate.py", argv)
        assert rc == 2 and option in err and len(err.strip().splitlines()) == 1


def test_shielded_team_comes_home_around_the_depot():
    """The K = 4 return-to-base mission of docs/teams.md on random-32-32-20 (battery a quarter of
    the budget, no dock action): the depot's bases are next to each other, so the shield plans
    home around the mates' bases and a robot at home stays there by bumping into a mate that
    cannot leave first; every robot ends on its base (one was stranded before)."""
    from permqn.planners.team import TeamSafeReturn

    env = TeamEnv("permqn/data/maps/random-32-32-20.map", robots=4, batch_size=(1,), seed=4, include_known_map=True,
                  budget_factor=0.25, return_to_base=True)
    ck = checkpoint.read_checkpoint("permqn/data/models/team-es.pt")
    eps, _ = run_team_episodes(env, TeamSafeReturn(tw.policy_from_checkpoint(ck, "team-es.pt")(env), env))
    assert eps[0]["robot_returned"] == [1.0, 1.0, 1.0, 1.0]
