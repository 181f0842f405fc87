"""Tests for permqn.planners.classical: the planner, the random/frontier/boustrophedon policies, SafeReturn."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from permqn.planners import make_baseline
from permqn.planners.classical import (
    KNOWN_FREE,
    NOT_OBSTACLE,
    OPEN,
    BoustrophedonPolicy,
    FrontierPolicy,
    RandomPolicy,
)
from permqn.planners.safety import SafeReturn
from permqn.world.search import shortest_path
from permqn.envs.coverage import FREE, OBSTACLE, UNKNOWN, VISITED, CoverageEnv
from permqn.evaluation.episodes import run_episodes

U, F, O, V = UNKNOWN, FREE, OBSTACLE, VISITED
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3

# 6x6 map with obstacles ('@'), one enclosed pocket at the bottom-right corner (never coverable).
MAP_6X6 = [
    "......",
    ".@@.@.",
    ".@....",
    "...@@.",
    ".@..@@",
    "...@@.",
]
GRID_6X6 = np.array([[ch == "@" for ch in row] for row in MAP_6X6])


def hand_td(known: list[np.ndarray], pos: list[tuple[int, int]], step_count: int = 5) -> TensorDict:
    """A step TensorDict built by hand (no env): what the robots know, where they are."""
    B = len(known)
    return TensorDict(
        {
            "known_map": torch.tensor(np.stack(known), dtype=torch.int8),
            "position": torch.tensor(pos, dtype=torch.long),
            "base": torch.tensor(pos, dtype=torch.long),
            "energy": torch.full((B, 1), 100.0),
            "step_count": torch.full((B, 1), step_count, dtype=torch.long),
        },
        batch_size=[B],
    )


# ----------------------------------------------------------------------------------------------
# The planner
# ----------------------------------------------------------------------------------------------


def test_shortest_path_nearest_target_and_goal():
    # 3 x 4 known map (flat index = 4 * row + col):
    #   V V O U
    #   V O F V
    #   V V V V
    codes = bytes([V, V, O, U, V, O, F, V, V, V, V, V])
    # From cell 0 the nearest open cell (F or U) is F at (1,2) = 6: 0 -> 4 -> 8 -> 9 -> 10 -> 6
    # (5 moves; U at 3 needs 0..8..11 -> 7 -> 3 = 7 moves; the obstacles at 2 and 5 block the rest).
    assert shortest_path(codes, 3, 4, 0, NOT_OBSTACLE, target=OPEN) == [4, 8, 9, 10, 6]
    # Paths home cross sensed free cells only; from 3 (unknown is fine as a start) to goal 0:
    # 3 -> 7 -> 11 -> 10 -> 9 -> 8 -> 4 -> 0 (7 moves, the short way through 2 is an obstacle).
    assert shortest_path(codes, 3, 4, 3, KNOWN_FREE, goal=0) == [7, 11, 10, 9, 8, 4, 0]
    assert shortest_path(codes, 3, 4, 0, KNOWN_FREE, goal=0) == []


def test_shortest_path_unreachable_is_none():
    # V O F : the free cell is walled off by the obstacle.
    codes = bytes([V, O, F])
    assert shortest_path(codes, 1, 3, 0, NOT_OBSTACLE, target=OPEN) is None
    assert shortest_path(codes, 1, 3, 0, KNOWN_FREE, goal=2) is None


# ----------------------------------------------------------------------------------------------
# Frontier
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 4])
def test_frontier_covers_6x6_with_obstacles(batch):
    env = CoverageEnv(GRID_6X6, batch_size=[batch], seed=1, include_known_map=True)
    metrics, _ = run_episodes(env, make_baseline("frontier", env))
    assert [m["coverage"] for m in metrics] == [1.0] * batch
    # n_free: 36 cells - 11 obstacles (0+3+1+2+3+2 per row) - the walled-off pocket (5,5) = 24.
    assert [m["n_free"] for m in metrics] == [24.0] * batch


# The known map of the planning test (robot R at (0,0), visited; the only target F at (2,2)):
#   R V V
#   V O V
#   V O F
# The shortest path is right, right, down, down. Breadth-first order tries "down" first, whose
# branch (1,0), (2,0) is a dead end, so a planner that does not search picks DOWN.
KNOWN_3X3 = np.array([[V, V, V], [V, O, V], [V, O, F]], dtype=np.int8)
VARIANTS = [  # (known map, robot cell, first action of the shortest path)
    (KNOWN_3X3, (0, 0), RIGHT),
    (KNOWN_3X3.T.copy(), (0, 0), DOWN),  # transposed: right <-> down
    (KNOWN_3X3[:, ::-1].copy(), (0, 2), LEFT),  # mirrored left-right
    (KNOWN_3X3.T[::-1, :].copy(), (2, 0), UP),  # transposed, then mirrored up-down
]


@pytest.mark.parametrize("batch", [1, 4])
def test_frontier_reads_only_the_known_map(batch):
    # The env's true map is all free; a policy reading it would see no obstacle at all.
    env = CoverageEnv(np.zeros((3, 3), bool), batch_size=[batch], include_known_map=True)
    policy = make_baseline("frontier", env)
    variants = VARIANTS[:batch]
    td = policy(hand_td([k for k, _, _ in variants], [p for _, p, _ in variants]))
    assert td["action"].tolist() == [a for _, _, a in variants]
    assert td["action"].dtype == torch.long and td["action"].shape == (batch,)


@pytest.mark.parametrize("batch", [1, 4])
def test_frontier_prefers_known_free_neighbour(batch):
    # Robot at (1,1): up is unknown, down known free, left/right obstacles -> DOWN (known free
    # beats unknown, our tie-break). Both are targets at distance 1.
    known = np.array([[O, U, O], [O, V, O], [O, F, O]], dtype=np.int8)
    td = FrontierPolicy()(hand_td([known] * batch, [(1, 1)] * batch))
    assert td["action"].tolist() == [DOWN] * batch


def test_frontier_unbatched_td_gives_scalar_action():
    td = hand_td([KNOWN_3X3], [(0, 0)])[0]
    assert td.batch_size == torch.Size([])
    out = FrontierPolicy()(td)
    assert out["action"].shape == () and int(out["action"]) == RIGHT


def test_frontier_goes_home_when_done():
    # Everything reachable is visited; robot at (0,2), base at (0,0) -> walk LEFT.
    known = np.array([[V, V, V], [O, O, O]], dtype=np.int8)
    td = hand_td([known], [(0, 2)])
    td["base"] = torch.tensor([[0, 0]])
    assert FrontierPolicy()(td)["action"].tolist() == [LEFT]
    # At the base it stays: up is off the map, a bump that keeps it there.
    td = hand_td([known], [(0, 0)])
    assert FrontierPolicy()(td)["action"].tolist() == [UP]


def test_missing_known_map_is_a_clear_error():
    td = hand_td([KNOWN_3X3], [(0, 0)]).exclude("known_map")
    with pytest.raises(KeyError, match="include_known_map"):
        FrontierPolicy()(td)


# ----------------------------------------------------------------------------------------------
# Boustrophedon
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize(
    "start, steps",
    [
        # From a corner the sweep is a perfect serpentine: down 4, right 1, up 4, right 1, down 4,
        # right 1, up 4, right 1, down 4 = 24 = n_free - 1 moves (steps_ratio 1.0).
        ((0, 0), 24),
        # From the centre (priority up, down, right, left): up 2, right 1, down 4, right 1, up 4
        # (13 cells), backtrack 3 to (0,1), down 4, right 1, up 1, backtrack 2 to (3,0), up 3,
        # backtrack 4 to (4,0): 12 + 3 + 6 + 2 + 3 + 4 = 30 moves, steps_ratio 30 / 24 = 1.25.
        ((2, 2), 30),
    ],
)
def test_boustrophedon_empty_5x5(batch, start, steps):
    env = CoverageEnv(np.zeros((5, 5), bool), batch_size=[batch], start=start, include_known_map=True)
    metrics, _ = run_episodes(env, make_baseline("boustrophedon", env))
    for m in metrics:
        assert m["coverage"] == 1.0
        assert m["steps"] == steps and m["bumps"] == 0
        assert m["steps_ratio"] == pytest.approx(steps / 24)


@pytest.mark.parametrize("batch", [1, 4])
def test_boustrophedon_covers_6x6_with_obstacles(batch):
    env = CoverageEnv(GRID_6X6, batch_size=[batch], seed=2, include_known_map=True)
    metrics, _ = run_episodes(env, BoustrophedonPolicy(env))
    assert [m["coverage"] for m in metrics] == [1.0] * batch


def test_boustrophedon_backtracks_to_nearest_open_cell():
    # Robot at (1,1) with no open neighbour; open cells: U at (0,3) (3 moves away via (1,2),
    # (1,3)) and F at (2,0) (2 moves via (1,0)). The nearest is (2,0): first move LEFT.
    known = np.array([[O, V, O, U], [V, V, V, V], [F, O, O, O]], dtype=np.int8)
    td = BoustrophedonPolicy()(hand_td([known], [(1, 1)]))
    assert td["action"].tolist() == [LEFT]


# ----------------------------------------------------------------------------------------------
# Random
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 4])
def test_random_is_reproducible_by_seed(batch):
    td = hand_td([KNOWN_3X3] * batch, [(0, 0)] * batch)

    def actions(seed):
        policy = make_baseline("random", None, seed=seed)
        return torch.stack([policy(td.clone())["action"] for _ in range(20)])

    a = actions(3)
    assert torch.equal(a, actions(3))
    assert not torch.equal(a, actions(4))
    assert a.shape == (20, batch) and a.min() >= 0 and a.max() <= 3


def test_random_episode_is_reproducible():
    def run(seed):
        env = CoverageEnv(GRID_6X6, batch_size=[2], seed=0, include_known_map=True)
        return run_episodes(env, RandomPolicy(env, seed=seed))[0]

    assert run(5) == run(5)


# ----------------------------------------------------------------------------------------------
# SafeReturn
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("wrapped", [False, True])
def test_safe_return_brings_the_robot_home(batch, wrapped):
    # A 1 x 12 corridor, base (0,0), budget 10 energy units, return_to_base.
    # Frontier alone walks right 10 times and ends at (0,10), 11 of 12 cells, not home.
    # SafeReturn (margin 2) lets the wrapped policy act while E >= d + 2 + 2; after k moves right
    # E = 10 - k and d = k, so it takes over at k = 4 (6 < 4 + 4), walks 4 moves home (E = 2)
    # and stays by bumping the map edge twice: 10 steps, path 8, 2 bumps, 5 of 12 cells.
    env = CoverageEnv(np.zeros((1, 12), bool), batch_size=[batch], start=(0, 0), energy_budget=10,
                      return_to_base=True, include_known_map=True)
    policy = make_baseline("frontier", env)
    if wrapped:
        policy = SafeReturn(policy, env)
    metrics, _ = run_episodes(env, policy)
    for m in metrics:
        assert m["steps"] == 10
        if wrapped:
            assert (m["returned"], m["path_length"], m["bumps"]) == (1.0, 8, 2)
            assert m["coverage"] == pytest.approx(5 / 12)
        else:
            assert (m["returned"], m["path_length"], m["bumps"]) == (0.0, 10, 0)
            assert m["coverage"] == pytest.approx(11 / 12)


def test_safe_return_keeps_out_of_the_way_when_energy_suffices():
    # Plenty of energy: the wrapped policy's action passes through unchanged.
    td = hand_td([KNOWN_3X3], [(0, 0)])
    assert SafeReturn(FrontierPolicy())(td)["action"].tolist() == [RIGHT]


def test_safe_return_margin_is_checked():
    with pytest.raises(ValueError, match="margin"):
        SafeReturn(FrontierPolicy(), margin=-1)


def test_make_baseline_unknown_name():
    with pytest.raises(ValueError, match="frontier"):
        make_baseline("dijkstra", None)


# ----------------------------------------------------------------------------------------------
# Warnsdorff's tie-break
# ----------------------------------------------------------------------------------------------


def _warnsdorff_case() -> np.ndarray:
    """5 x 5 known map, robot at (2, 2) heading up: the cell above (known free) has 3 open
    neighbours, the one to the right (known free) only 1; left and down are known obstacles."""
    k = np.full((5, 5), U, dtype=np.int8)
    k[2, 2] = V
    k[1, 2] = F   # up: open neighbours (0, 2), (1, 1), (1, 3) unknown -> 3
    k[2, 3] = F   # right: open neighbours (1, 3) only -> 1
    k[3, 3] = O
    k[2, 4] = O
    k[2, 1] = O   # left
    k[3, 2] = O   # down
    return k


def test_warnsdorff_takes_the_most_constrained_open_neighbour():
    from permqn.planners.classical import WarnsdorffPolicy, open_neighbours

    k = _warnsdorff_case()
    codes = k.tobytes()
    assert open_neighbours(codes, 5, 5, 1 * 5 + 2) == 3
    assert open_neighbours(codes, 5, 5, 2 * 5 + 3) == 1
    td = hand_td([k], [(2, 2)], step_count=0)
    # frontier: both candidates are known free, the heading (up) breaks the tie
    assert int(FrontierPolicy()(td.clone())["action"]) == UP
    assert int(WarnsdorffPolicy()(td.clone())["action"]) == RIGHT
    assert isinstance(make_baseline("warnsdorff"), WarnsdorffPolicy)


def test_warnsdorff_covers_the_hand_made_map():
    env = CoverageEnv(GRID_6X6, batch_size=[2], start=(0, 0), include_known_map=True)
    metrics, _ = run_episodes(env, make_baseline("warnsdorff", env))
    assert all(m["coverage"] == 1.0 for m in metrics)
