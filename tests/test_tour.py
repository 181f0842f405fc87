"""The known-map optimum (permqn.planners.tour): the tour solver on maps whose optimum is known, the
simple lower bound on hand-made grids, and the tour follower (known-map) walking exactly the tour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from permqn.common.maps import coverable_mask, load_map
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.episodes import run_episodes
from permqn.planners import make_baseline
from permqn.planners import tour as tour_mod
from permqn.planners.reference import KnownMapPolicy
from permqn.planners.tour import solve_tour, steps_lower_bound


def grid(rows: list[str]) -> np.ndarray:
    return np.array([[ch == "@" for ch in row] for row in rows])


# A serpentine corridor: one path of 17 cells, the base at one end.
SERPENT = grid([
    ".....",
    "@@@@.",
    ".....",
    ".@@@@",
    ".....",
])

# A comb: a spine of 7 cells (row 0) with 4 teeth of 2 cells below columns 0, 2, 4, 6. From (0, 0),
# every tooth but the one the walk ends in is walked in and out (4 moves), the spine once (6):
# 6 + 3 * 4 + 2 = 20 moves, and no walk does better (each tooth edge is crossed twice unless the
# walk ends in that tooth, each spine edge at least once).
COMB = grid([
    ".......",
    ".@.@.@.",
    ".@.@.@.",
])


def check_walk(obstacle: np.ndarray, base, tour) -> None:
    """The walk starts at the base, moves between 4-neighbours over free cells, covers every
    coverable cell, and its tour lists each coverable cell once."""
    walk = tour.walk
    assert walk[0] == tuple(base)
    assert len(walk) == tour.steps + 1
    for (r, c), (rr, cc) in zip(walk, walk[1:]):
        assert abs(r - rr) + abs(c - cc) == 1 and not obstacle[rr, cc]
    cells = {tuple(rc) for rc in np.argwhere(coverable_mask(obstacle, base)).tolist()}
    assert set(walk) == cells
    assert len(tour.order) == len(cells) == tour.n_free and set(tour.order) == cells
    assert tour.order[0] == tuple(base)


@pytest.mark.parametrize("shape", [(1, 1), (1, 2), (4, 4), (5, 6), (9, 7)])
def test_empty_room_is_a_serpentine(shape):
    room = np.zeros(shape, dtype=bool)
    tour = solve_tour(room, (0, 0))
    check_walk(room, (0, 0), tour)
    assert tour.steps == room.size - 1
    assert tour.solved and tour.message == ""
    if room.size > 1:
        assert tour.steps_ratio == 1.0


def test_serpentine_corridor_from_its_end_and_from_its_middle():
    tour = solve_tour(SERPENT, (0, 0))
    check_walk(SERPENT, (0, 0), tour)
    assert tour.steps == 16
    # From the middle of the corridor (cell 9 of 17, counted from 1 along the path): the shorter
    # side (8 cells) is walked out and back, the other (8 cells) once: 16 + 8 moves.
    mid = (2, 2)
    tour = solve_tour(SERPENT, mid)
    check_walk(SERPENT, mid, tour)
    assert tour.steps == 24
    # Off-centre: (0, 2) has 2 cells behind it and 14 ahead.
    tour = solve_tour(SERPENT, (0, 2))
    assert tour.steps == 16 + 2


def test_comb_of_dead_ends():
    tour = solve_tour(COMB, (0, 0))
    check_walk(COMB, (0, 0), tour)
    assert tour.steps == 20
    # From the tip of the first tooth: the tooth is walked once, then as above: 2 + 6 + 2 * 4 + 2.
    tour = solve_tour(COMB, (2, 0))
    check_walk(COMB, (2, 0), tour)
    assert tour.steps == 18


def test_pockets_are_not_coverable_and_obstacles_are_walls():
    room = grid([
        "...@..",
        ".@.@..",
        "...@..",
    ])
    tour = solve_tour(room, (0, 0))
    check_walk(room, (0, 0), tour)
    assert tour.n_free == 8 and tour.steps == 7  # a ring of 8 cells, walked once round


def test_the_solver_is_deterministic_and_cached():
    rng = np.random.default_rng(5)
    room = rng.random((14, 14)) < 0.2
    room[0, 0] = False
    first = solve_tour(room, (0, 0), effort=5, seed=3)
    assert solve_tour(room, (0, 0), effort=5, seed=3) is first  # the cache
    tour_mod._CACHE.clear()
    again = solve_tour(room, (0, 0), effort=5, seed=3)
    assert again is not first and again.order == first.order and again.walk == first.walk
    check_walk(room, (0, 0), again)
    assert steps_lower_bound(room, (0, 0)) <= again.steps
    # the iterated local search never loses to the local search alone
    assert again.steps <= solve_tour(room, (0, 0), effort=0).steps


def test_above_the_cap_there_is_only_the_bound():
    room = np.zeros((6, 6), dtype=bool)
    tour = solve_tour(room, (0, 0), max_cells=20)
    assert not tour.solved and tour.steps is None and tour.steps_ratio is None and tour.walk == []
    assert tour.lower_bound == 35 and "above the solver's cap of 20" in tour.message


# ----------------------------------------------------------------------------------------------
# steps_lower_bound
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rows, base, bound", [
    (["."], (0, 0), 0),                              # one cell: nothing to walk
    ([".."], (0, 0), 1),                             # two dead ends: the walk's two ends
    ([".....", ], (0, 2), 4),                        # a corridor: 2 dead ends, no revisit forced
    ([".@.", "...", ".@."], (1, 1), 6 + 2),          # an H: 4 dead ends -> 2 revisits
    (["@.@", "...", "@.@"], (1, 1), 4 + 2),          # a plus: 4 arms of one cell, 5 cells
    (["....", "....", "...."], (0, 0), 11),          # a room: no dead end
    ([".......", ".@.@.@.", ".@.@.@."], (0, 0), 14 + 2),  # the comb: 4 tips -> 2 (the optimum is 20)
    (["..@..", "..@.."], (0, 0), 3),                 # the other side of the wall is not coverable
])
def test_steps_lower_bound_on_hand_made_grids(rows, base, bound):
    g = grid(rows)
    assert steps_lower_bound(g, base) == bound
    tour = solve_tour(g, base)
    assert tour.lower_bound == bound <= tour.steps


def test_steps_lower_bound_rejects_a_base_on_an_obstacle():
    with pytest.raises(ValueError, match="obstacle"):
        steps_lower_bound(grid(["@."]), (0, 0))


# ----------------------------------------------------------------------------------------------
# The tour follower (eval.py --policy known-map)
# ----------------------------------------------------------------------------------------------


def _episodes(grids, batch=1, start=(0, 0), policy=None):
    env = CoverageEnv(grids, batch_size=[batch], start=start, include_known_map=True, seed=0,
                      obs_crop=3, obs_scales=(1,), obs_global=False)
    policy = policy(env) if policy is not None else make_baseline("known-map", env)
    return env, policy, run_episodes(env, policy)[0]


@pytest.mark.parametrize("rows", [COMB, SERPENT, grid([
    "..........",
    ".@@..@....",
    ".@...@@.@.",
    "....@.....",
    ".@@.....@.",
    "...@..@...",
])])
def test_known_map_policy_walks_exactly_the_tour(rows):
    env, policy, (ep,) = _episodes(rows)
    tour = policy.tours[0]
    assert ep["coverage"] == 1.0 and ep["bumps"] == 0
    assert ep["steps"] == tour.steps == solve_tour(rows, (0, 0)).steps


def test_known_map_policy_on_a_batch_of_random_maps_with_random_bases():
    from permqn.common.maps import RandomMaps
    import torch

    grids = RandomMaps(16, 16, 0.25).sample(3, torch.Generator().manual_seed(7)).numpy()
    env, policy, eps = _episodes(grids, batch=3, start=None)
    bases = env.base.tolist()
    for b, ep in enumerate(eps):
        assert ep["coverage"] == 1.0 and ep["bumps"] == 0
        assert ep["steps"] == solve_tour(grids[b], bases[b]).steps


def test_known_map_policy_above_the_cap_walks_the_greedy_tour():
    room = np.zeros((5, 5), dtype=bool)
    room[1:4, 2] = True
    with pytest.warns(UserWarning, match="above the solver's cap of 4"):
        env, policy, (ep,) = _episodes(room, policy=lambda env: KnownMapPolicy(env, max_cells=4))
    assert not policy.tours[0].solved
    _, _, (greedy,) = _episodes(room, policy=lambda env: make_baseline("known-map-greedy", env))
    assert ep["coverage"] == 1.0 and ep["steps"] == greedy["steps"]


@pytest.mark.slow
def test_a_shipped_map_within_3_percent_of_lkh():
    """random-32-32-20 from its first free cell: LKH-3 gives steps_ratio 1.089."""
    import permqn

    obstacle = load_map(Path(permqn.__file__).parent / "data" / "maps" / "random-32-32-20.map")
    base = tuple(int(v) for v in np.argwhere(~obstacle)[0])
    tour = solve_tour(obstacle, base)
    check_walk(obstacle, base, tour)
    assert tour.steps_ratio <= 1.089 * 1.03
