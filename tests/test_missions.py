"""Tests for permqn.world.missions and its env hooks: dock, recharge, stranding, the known path home."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from permqn.planners.classical import KNOWN_FREE, shortest_path
from permqn.envs.coverage import FREE, CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.evaluation.metrics import episode_metrics
from permqn.world.missions import (
    DOCK,
    NO_PATH,
    MissionRules,
    charge_energy,
    coverage_per_charge,
    dock_phase,
    draw_charge_limits,
    home_distance_field,
    mission_end,
    relax_home_distance,
)

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
CORRIDOR = np.zeros((1, 6), bool)  # 1 x 6, base (0, 0)


def act(env, td, action):
    td = td.clone()
    td["action"] = torch.full(env.batch_size, action, dtype=torch.long)
    return env.step(td)["next"]


def scalar(td, key):
    return td[key].reshape(-1)[0].item()


# ----------------------------------------------------------------------------------------------
# Pure rules
# ----------------------------------------------------------------------------------------------


def test_rules_validate_and_recharge_implies_dock_and_return():
    rules = MissionRules(recharge=2)
    assert rules.dock and rules.return_to_base and rules.n_actions == 5
    assert MissionRules().n_actions == 4 and not MissionRules().active
    with pytest.raises(ValueError, match="charge_steps"):
        MissionRules(charge_steps=0)
    with pytest.raises(ValueError, match="recharge"):
        MissionRules(recharge=-1)


def test_dock_phase_by_hand():
    rules = MissionRules(recharge=1, charge_steps=3)
    # robot 0 docks at the base (starts a charge), 1 docks away from it (wasted), 2 is charging
    # (its action is ignored), 3 docks at the base with its only charge used (ends the episode).
    out = dock_phase(
        action=torch.tensor([DOCK, DOCK, RIGHT, DOCK]),
        at_base=torch.tensor([True, False, True, True]),
        charge_left=torch.tensor([0, 0, 2, 0]),
        charges=torch.tensor([0, 0, 1, 1]),
        covered=torch.tensor([False, False, False, False]),
        rules=rules,
    )
    assert out["hold"].tolist() == [True, True, True, True]
    assert out["end_dock"].tolist() == [False, False, False, True]
    assert out["charging"].tolist() == [True, False, True, False]
    assert out["free_step"].tolist() == [True, False, True, True]
    assert out["charge_left"].tolist() == [2, 0, 1, 0]
    assert out["charges"].tolist() == [1, 0, 1, 1]
    # Without the dock option nothing holds.
    plain = dock_phase(torch.tensor([DOCK]), torch.tensor([True]), torch.tensor([0]), torch.tensor([0]),
                       torch.tensor([False]), MissionRules())
    assert not plain["hold"].any()


def test_charge_energy_by_hand():
    # budget 9, 3 charging steps: +3 per step, the last tops up to 9.
    e = charge_energy(torch.tensor([0.0, 7.0, 1.0, 4.0]), torch.tensor([9.0] * 4),
                      torch.tensor([True, True, True, False]), torch.tensor([2, 1, 0, 0]), 3)
    assert e.tolist() == [3.0, 9.0, 9.0, 4.0]


def test_mission_end_by_hand():
    t = lambda *v: torch.tensor(v)  # noqa: E731
    covered, at_base, empty = t(True, False, False, False), t(True, False, True, True), t(False, True, True, True)
    end_dock, charges, left = t(False, False, False, False), t(0, 0, 0, 2), t(0, 0, 0, 0)
    term, success, stranded = mission_end(covered, at_base, empty, end_dock, charges, left, MissionRules(recharge=2))
    # covered and home; stranded; empty at home with charges left (may dock); empty at home, none left.
    assert term.tolist() == [True, True, False, True]
    assert success.tolist() == [True, False, False, False]
    assert stranded.tolist() == [False, True, False, False]
    # Plain coverage: an empty battery ends the episode but nobody is stranded.
    term, _, stranded = mission_end(covered, at_base, empty, end_dock, charges, left, MissionRules())
    assert term.tolist() == [True, True, True, True] and not stranded.any()
    assert coverage_per_charge(0.9, 2) == pytest.approx(0.3)


# ----------------------------------------------------------------------------------------------
# Dock semantics in the env
# ----------------------------------------------------------------------------------------------


def test_dock_off_by_default_keeps_the_papers_four_actions():
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=10)
    assert env.action_spec.space.n == 4 and "stranded" not in env.reset().keys()


@pytest.mark.parametrize("batch", [(), (3,)])
def test_dock_away_from_base_costs_a_step_and_does_nothing(batch):
    env = CoverageEnv(CORRIDOR, batch_size=batch, start=(0, 0), energy_budget=10, return_to_base=True, dock=True)
    check_env_specs(env)
    assert env.action_spec.space.n == 5
    td = env.reset()
    td = act(env, td, RIGHT)
    before = {k: td[k].clone() for k in ("position", "energy", "bumps", "path_length", "n_visited")}
    td = act(env, td, DOCK)
    assert (td["position"] == before["position"]).all()
    assert (td["energy"] == before["energy"] - 1).all()  # a wasted action costs like a bump
    assert (td["bumps"] == before["bumps"]).all() and (td["path_length"] == before["path_length"]).all()
    assert (td["step_count"] == 2).all() and not td["done"].any()


def test_dock_at_base_ends_a_return_to_base_episode_returned():
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=10, return_to_base=True, dock=True)
    td = env.reset()
    for a in (RIGHT, RIGHT, LEFT, LEFT):
        td = act(env, td, a)
    assert not td["done"].any()
    td = act(env, td, DOCK)
    assert td["terminated"].all() and scalar(td, "energy") == 6  # docking at the base is free
    m = episode_metrics(td, return_to_base=True)
    assert (m["returned"], m["stranded"], m["charges"], m["success"]) == (1.0, 0.0, 0.0, 0.0)
    assert m["coverage"] == pytest.approx(3 / 6)


# ----------------------------------------------------------------------------------------------
# Recharge and stranding on a hand-made map
# ----------------------------------------------------------------------------------------------


def test_recharge_refills_at_the_base_over_the_charging_steps():
    # budget 4, 2 charging steps of +2 each; two charges at most.
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=4, recharge=2, charge_steps=2)
    assert env.return_to_base and env.dock
    td = env.reset()
    for a in (RIGHT, RIGHT, LEFT, LEFT):  # out and back: the battery is empty at the base
        td = act(env, td, a)
    assert scalar(td, "energy") == 0 and not td["done"].any()  # at the base with charges left
    td = act(env, td, DOCK)
    assert (scalar(td, "energy"), scalar(td, "charges"), scalar(td, "charging")) == (2, 1, 1)
    td = act(env, td, RIGHT)  # ignored: still charging
    assert (scalar(td, "energy"), scalar(td, "charging")) == (4, 0)
    assert td["position"].tolist() == [0, 0] and scalar(td, "step_count") == 6
    for _ in range(3):  # out on the second battery: one new cell per move
        td = act(env, td, RIGHT)
    assert scalar(td, "n_visited") == 4 and scalar(td, "energy") == 1 and not td["done"].any()


def test_a_robot_out_of_energy_away_from_home_is_stranded_counted_once():
    env = CoverageEnv(CORRIDOR, batch_size=[2], start=(0, 0), energy_budget=3, recharge=1, include_known_map=True)

    class Right(torch.nn.Module):
        def forward(self, td):
            td["action"] = torch.full(td.batch_size, RIGHT, dtype=torch.long)
            return td

    metrics, _ = run_episodes(env, Right())
    for m in metrics:
        assert (m["stranded"], m["returned"], m["steps"], m["charges"]) == (1.0, 0.0, 3, 0.0)
        assert m["coverage_per_charge"] == pytest.approx(4 / 6)
    # The stranded flag belongs to that last step only: a fresh episode starts unstranded.
    assert not env.reset()["stranded"].any()


def test_charges_used_up_then_dock_ends_the_episode():
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=4, recharge=1)
    td = env.reset()
    for a in (RIGHT, LEFT, DOCK, RIGHT, LEFT):
        td = act(env, td, a)
    assert scalar(td, "charges") == 1 and not td["done"].any()
    td = act(env, td, DOCK)  # no charge left: docking ends the mission at home
    m = episode_metrics(td, return_to_base=True)
    assert td["terminated"].all() and (m["returned"], m["stranded"], m["charges"]) == (1.0, 0.0, 1.0)


def test_a_second_battery_spent_too_far_out_strands_the_robot():
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=4, recharge=3)
    td = env.reset()
    for a in (RIGHT, RIGHT, LEFT, LEFT, DOCK, RIGHT, RIGHT, RIGHT):
        td = act(env, td, a)
    assert not td["done"].any() and scalar(td, "energy") == 1
    td = act(env, td, RIGHT)  # the battery runs out at (0, 4)
    assert td["terminated"].all() and scalar(td, "stranded") and scalar(td, "charges") == 1


PLUS = np.array([[c == "@" for c in row] for row in ["@@.@@", "@@.@@", ".....", "@@.@@", "@@.@@"]])


def test_recharge_mission_covers_a_map_over_several_charges():
    # A plus-shaped map, base at its centre, arms of 2 cells; a battery of 4 covers one arm and
    # back, so the map takes four batteries: three charges, and ends covered at home.
    env = CoverageEnv(PLUS, start=(2, 2), energy_budget=4, recharge=3)
    td = env.reset()
    for arm in (UP, DOWN, LEFT, RIGHT):
        back = {UP: DOWN, DOWN: UP, LEFT: RIGHT, RIGHT: LEFT}[arm]
        for a in (arm, arm, back, back):
            assert not td["done"].any()
            td = act(env, td, a)
        if arm != RIGHT:
            assert scalar(td, "energy") == 0
            td = act(env, td, DOCK)
            assert scalar(td, "energy") == 4
    m = episode_metrics(td, return_to_base=True)
    assert td["terminated"].all()
    assert (m["coverage"], m["success"], m["stranded"], m["charges"], m["steps"]) == (1.0, 1.0, 0.0, 3.0, 19)
    assert m["coverage_per_charge"] == pytest.approx(0.25)


def test_recharge_max_steps_cover_every_battery():
    env = CoverageEnv(CORRIDOR, start=(0, 0), energy_budget=4, recharge=2, charge_steps=3)
    env.reset()
    assert int(env._max_steps[0]) == 2 * 4 * 3 + 2 * 3


def test_recharge_fraction_mixes_return_to_base_episodes_per_robot():
    # 64 robots, half of the episodes may charge (seeded draw), the others are return_to_base ones.
    B = 64
    env = CoverageEnv(CORRIDOR, batch_size=(B,), start=(0, 0), energy_budget=4, recharge=2, charge_steps=1,
                      recharge_fraction=0.5, seed=3)
    td = env.reset()
    limits = env.world.max_charges.clone()
    assert set(limits.tolist()) == {0, 2} and 10 < int((limits > 0).sum()) < 54
    again = CoverageEnv(CORRIDOR, batch_size=(B,), start=(0, 0), energy_budget=4, recharge=2, charge_steps=1,
                        recharge_fraction=0.5, seed=3)
    again.reset()
    assert torch.equal(again.world.max_charges, limits)  # seeded
    # each robot's horizon follows its own mission
    assert env._max_steps.view(-1).tolist() == [8 * 3 + 2 if n else 8 for n in limits.tolist()]
    for a in (RIGHT, LEFT):
        td = act(env, td, a)
    td = act(env, td, DOCK)  # at the base: a charge where allowed, else the end of a return_to_base episode
    charged = limits > 0
    assert torch.equal(td["charges"].view(-1), charged.long())
    assert torch.equal(td["terminated"].view(-1), ~charged)
    assert (td["energy"].view(-1)[charged] == 4).all()


def test_recharge_fraction_limit_zero_is_return_to_base():
    # a robot of limit 0 in a recharge env ends like one of a return_to_base env: an empty battery
    # at the base ends the episode, a dock at the base returns it.
    rules = MissionRules(recharge=3, recharge_fraction=0.0)
    assert draw_charge_limits(rules, 5, np.random.default_rng(0), "cpu").tolist() == [0] * 5
    assert draw_charge_limits(MissionRules(recharge=3), 2, None, "cpu").tolist() == [3, 3]  # no draw at 1
    limit = torch.tensor([0, 3])
    term, _, _ = mission_end(torch.tensor([False, False]), torch.tensor([True, True]), torch.tensor([True, True]),
                             torch.tensor([False, False]), torch.tensor([0, 0]), torch.tensor([0, 0]), rules, limit)
    assert term.tolist() == [True, False]
    out = dock_phase(torch.tensor([DOCK, DOCK]), torch.tensor([True, True]), torch.tensor([0, 0]),
                     torch.tensor([0, 0]), torch.tensor([False, False]), rules, limit)
    assert out["end_dock"].tolist() == [True, False] and out["charges"].tolist() == [0, 1]
    with pytest.raises(ValueError, match="recharge_fraction"):
        MissionRules(recharge=1, recharge_fraction=1.5)


def test_recharge_fraction_one_keeps_seeded_resets():
    kw = dict(batch_size=(8,), energy_budget=30, recharge=2, seed=5)
    grid = np.zeros((6, 6), bool)
    x, y = CoverageEnv(grid, **kw), CoverageEnv(grid, recharge_fraction=1.0, **kw)
    assert torch.equal(x.reset()["position"], y.reset()["position"])
    assert (x.world.max_charges == 2).all()


# ----------------------------------------------------------------------------------------------
# The known path home
# ----------------------------------------------------------------------------------------------

U_MAP = np.array([[c == "@" for c in row] for row in [".....", "@@@@.", "....."]])


def test_home_distance_channel_on_a_corridor_map():
    # A U-shaped corridor: from (2, 0) the base (0, 0) is 2 rows away but 10 moves along the
    # corridor; the robot's known path is the corridor it walked.
    env = CoverageEnv(U_MAP, start=(0, 0), energy_budget=40, obs_home=True, return_to_base=True, dock=True)
    ch = env.channel_names.index("home_distance")
    td = env.reset()
    seen = [scalar(td, "home_distance")]
    for a in [RIGHT] * 4 + [DOWN] * 2 + [LEFT] * 4:
        td = act(env, td, a)
        seen.append(scalar(td, "home_distance"))
    assert seen == list(range(11))
    plane = td["observation"][ch].float()
    assert (plane == round(10 / 40 * 255)).all()


def test_home_distance_is_known_paths_only():
    # Nothing sensed yet beyond the base's neighbour ahead: the field knows only those cells.
    free = torch.zeros(1, 3, 5, dtype=torch.bool)
    free[0, 0, :3] = True
    field = home_distance_field(free, torch.tensor([[0, 0]]))
    assert field[0, 0, :3].tolist() == [0, 1, 2]
    assert (field[0, 1:] == NO_PATH).all() and (field[0, 0, 3:] == NO_PATH).all()
    # A new free cell next to the known ones: relaxation from the old field reaches it.
    free[0, 0, 3] = True
    assert relax_home_distance(field, free, torch.tensor([3]))[0, 0, 3] == 3
    # A shortcut: cells known along the long way round, then the short one appears.
    free = torch.zeros(1, 3, 3, dtype=torch.bool)
    free[0, 0, :] = free[0, :, 2] = free[0, 2, :] = True  # a U from (0, 0) round to (2, 0)
    field = home_distance_field(free, torch.tensor([[0, 0]]))
    assert field[0, 2, 0] == 6
    free[0, 1, 0] = True  # (1, 0) joins (0, 0) and (2, 0)
    field = relax_home_distance(field, free, torch.tensor([3]))
    assert field[0, 1, 0] == 1 and field[0, 2, 0] == 2 and field[0, 2, 1] == 3 and field[0, 2, 2] == 4


@pytest.mark.parametrize("dynamic", [0, 3])
def test_incremental_home_distance_matches_a_search_from_scratch(dynamic):
    from permqn.common.maps import RandomMaps

    env = CoverageEnv(RandomMaps(12, 12, 0.25), batch_size=[4], energy_budget=200, seed=3,
                      return_to_base=True, dock=True, dynamic_obstacles=dynamic, include_known_map=True)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(60):
        td["action"] = torch.randint(0, 4, (4,), generator=gen)
        td = env.step(td)["next"]
        if td["done"].any():
            break
        known = td["known_map"].numpy()
        for b in range(4):
            cell = int(td["position"][b, 0] * 12 + td["position"][b, 1])
            home = int(td["base"][b, 0] * 12 + td["base"][b, 1])
            path = shortest_path(known[b].tobytes(), 12, 12, cell, KNOWN_FREE, goal=home)
            want = -1 if path is None else len(path)
            assert int(td["home_distance"][b]) == want
        scratch = home_distance_field(env._known == FREE, env._base)
        assert torch.equal(scratch, env._home_dist)
