"""The team baselines (permqn.planners.team): the Burgard utility formulas by hand, and every
policy covering small maps with K robots (with and without the safe-return shield)."""

from __future__ import annotations

import math

import pytest
import torch

from permqn.common.maps import RandomMaps
from permqn.envs.team import TeamEnv
from permqn.planners.team import (TEAM_POLICIES, is_frontier, make_team_policy, reduce_utility, utility,
                                  visit_probability)
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED
from permqn.world.search import breadth_first_layers


def test_visit_probability_falls_linearly_to_zero_at_the_radius():
    assert visit_probability(0, 8) == 1.0
    assert visit_probability(2, 8) == 0.75
    assert visit_probability(8, 8) == 0.0 and visit_probability(12, 8) == 0.0


def test_utility_reduction_by_hand():
    assert reduce_utility(1.0, (0, 0), (3, 4), 10) == pytest.approx(0.5)  # d = 5: P = 0.5
    assert reduce_utility(0.8, (1, 1), (1, 1), 10) == 0.0
    # two targets: 1 * (1 - 0.5) * (1 - 0.75)
    assert utility((0, 0), [(3, 4), (0, 2)], 8) == pytest.approx((1 - (1 - 5 / 8)) * (1 - 0.75))
    assert utility((0, 0), [], 8) == 1.0


def test_breadth_first_layers_and_frontier_cells():
    # 3 x 3, all free and known, centre start: the 4 neighbours, then the 4 corners
    codes = bytes([FREE] * 9)
    layers = list(breadth_first_layers(codes, 3, 3, 4, (False, True, False, True)))
    assert layers == [[1, 7, 3, 5], [0, 2, 6, 8]]
    codes = bytes([VISITED, UNKNOWN, UNKNOWN, OBSTACLE, UNKNOWN, UNKNOWN, UNKNOWN, UNKNOWN, UNKNOWN])
    assert is_frontier(codes, 3, 3, 1) and not is_frontier(codes, 3, 3, 2) and not is_frontier(codes, 3, 3, 0)


def run(env, policy, limit=5000):
    td = env.reset()
    for _ in range(limit):
        td = policy(td)
        td = env.fast_step(td["agents", "action"])
        if bool(td["done"].all()):
            return td
    raise AssertionError("the team did not finish")


@pytest.mark.parametrize("name", TEAM_POLICIES)
@pytest.mark.parametrize("K,B", [(1, 2), (2, 1), (4, 2), (8, 1)])
def test_team_policies_cover_small_maps(name, K, B):
    env = TeamEnv(RandomMaps(12, 12, 0.2), robots=K, batch_size=(B,), seed=K, include_known_map=True)
    td = run(env, make_team_policy(name, env))
    assert (td["coverage"] == 1.0).all()
    assert (td["makespan"] > 0).all()


@pytest.mark.parametrize("name", TEAM_POLICIES)
def test_coverage_with_limited_communication(name):
    env = TeamEnv(torch.zeros(10, 14, dtype=torch.bool), robots=3, comm_range=2, seed=0, include_known_map=True)
    td = run(env, make_team_policy(name, env))
    assert td["coverage"].item() == 1.0


@pytest.mark.parametrize("name", TEAM_POLICIES)
def test_safe_return_brings_every_robot_home(name):
    env = TeamEnv(torch.zeros(12, 12, dtype=torch.bool), robots=3, batch_size=(2,), seed=0, include_known_map=True,
                  return_to_base=True, dock=True, budget_factor=1.0)
    td = run(env, make_team_policy(name, env, safe_return=True))
    a = td["agents"]
    assert not ((a["energy"] <= 0) & ~a["at_base"]).any()  # nobody stranded
    assert a["at_base"].all()


def test_coordination_spreads_the_robots():
    """On an open room the coordinated robots cover fewer cells twice than independent ones."""
    shared = {}
    for name in TEAM_POLICIES:
        env = TeamEnv(torch.zeros(16, 16, dtype=torch.bool), robots=4, start=(8, 8), include_known_map=True)
        td = run(env, make_team_policy(name, env))
        shared[name] = td["shared"].item()
    assert shared["coordinated-frontier"] < shared["frontier-team"]
    assert not math.isnan(shared["frontier-team"])


@pytest.mark.parametrize("name,map_name,seed", [("coordinated-frontier", "random-32-32-10", 3),
                                                ("frontier-team", "random-32-32-20", 4)])
def test_safe_return_depot_mission(name, map_name, seed):
    """The K = 4 return-to-base mission of docs/teams.md (battery a quarter of the budget, no dock
    action): the robots come home together into the depot, whose bases are side by side; the shield
    walks them home around the mates' bases, untangles two walks home that swap cells (on
    random-32-32-10 two walks home meet nose to nose in a corridor), and
    keeps a robot at home there. Every robot ends on its base."""
    env = TeamEnv(f"permqn/data/maps/{map_name}.map", robots=4, seed=seed, include_known_map=True,
                  return_to_base=True, budget_factor=0.25)
    td = run(env, make_team_policy(name, env, safe_return=True))
    a = td["agents"]
    assert a["at_base"].all() and not ((a["energy"] <= 0) & ~a["at_base"]).any()
