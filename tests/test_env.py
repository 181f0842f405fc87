"""Tests for permqn.envs.coverage.CoverageEnv against docs/spec.md#world and docs/spec.md#python-api and the module docstring.

Every expected number below was worked out by hand on small hand-made maps; the arithmetic is
in the comments. Conventions: actions 0 up, 1 down, 2 left, 3 right; cells are (row, col); cell
codes U = UNKNOWN 0, F = FREE 1, O = OBSTACLE 2, V = VISITED 3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import permqn
from permqn.envs.coverage import FREE, OBSTACLE, UNKNOWN, VISITED, CoverageEnv, observation_channels
from permqn.common.maps import RandomMaps

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
U, F, O, V = UNKNOWN, FREE, OBSTACLE, VISITED
MAP_FILE = Path(permqn.__file__).parent / "data" / "maps" / "random-32-32-20.map"

# The hand-made world of most tests (# = obstacle), 4 x 5, base (1, 0):
#
#        c0 c1 c2 c3 c4
#   r0    .  .  .  #  .
#   r1    B  #  .  .  .
#   r2    .  .  .  #  .
#   r3    #  .  .  .  .
#
# 20 cells - 4 obstacles = 16 free cells, all 4-connected to the base, so n_free = 16.
GRID = np.array(
    [
        [0, 0, 0, 1, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 0, 1, 0],
        [1, 0, 0, 0, 0],
    ],
    dtype=bool,
)
BASE = (1, 0)
N_FREE = 16

# A walk that covers GRID. Per step, worked out by hand with sensor_range 1:
# (action, position after, bump, new cell, bumps, revisits, path_length, n_visited,
#  free_unvisited [up, down, left, right], position_neighbours state).
#
# The neighbour state is cell * 16 + bits, cell = r * 5 + c, bit 1/2/4/8 = up/down/left/right
# neighbour "closed" (visited, known obstacle, or off the map). free_unvisited is a neighbour
# known FREE (sensed) and not visited. The sensor looks along the heading (= the last action).
#
# reset: at (1,0), heading up; sensor reveals (0,0) F. Neighbours: up (0,0) F -> free_unvisited;
#   down (2,0) U; left off-map -> 4; right (1,1) U. state 5*16 + 4 = 84.
WALK = [
    # 1 right: (1,1) is an obstacle -> bump, stay; (1,1) becomes O. bits 4 (left off) + 8 -> 80+12.
    (RIGHT, (1, 0), True, False, 1, 0, 0, 1, (1, 0, 0, 0), 92),
    # 2 down to (2,0), new; sensor (3,0) O. cell 10: up V 1, down O 2, left off 4, right U -> 160+7.
    (DOWN, (2, 0), False, True, 1, 0, 1, 2, (0, 0, 0, 0), 167),
    # 3 up to (1,0), a revisit; sensor (0,0) F again. cell 5: up F, down V 2, left 4, right O 8.
    (UP, (1, 0), False, False, 1, 1, 2, 2, (1, 0, 0, 0), 94),
    # 4 up to (0,0), new; sensor off-map. cell 0: up off 1, down V 2, left off 4, right U -> 7.
    (UP, (0, 0), False, True, 1, 1, 3, 3, (0, 0, 0, 0), 7),
    # 5 up again: off the map -> bump (nothing to mark), same cell, same state 7.
    (UP, (0, 0), True, False, 2, 1, 3, 3, (0, 0, 0, 0), 7),
    # 6 right into the never-sensed (0,1), new; sensor (0,2) F. cell 1: up off 1, down O 2,
    #   left V 4, right F -> 16 + 7.
    (RIGHT, (0, 1), False, True, 2, 1, 4, 4, (0, 0, 0, 1), 23),
    # 7 right to (0,2); sensor (0,3) O. cell 2: up off 1, down U, left V 4, right O 8 -> 32+13.
    (RIGHT, (0, 2), False, True, 2, 1, 5, 5, (0, 0, 0, 0), 45),
    # 8 down to (1,2); sensor (2,2) F. cell 7: up V 1, down F, left O 4, right U -> 112+5.
    (DOWN, (1, 2), False, True, 2, 1, 6, 6, (0, 1, 0, 0), 117),
    # 9 right to (1,3); sensor (1,4) F. cell 8: up O 1, down U, left V 4, right F -> 128+5.
    (RIGHT, (1, 3), False, True, 2, 1, 7, 7, (0, 0, 0, 1), 133),
    # 10 right to (1,4); sensor off. cell 9: up U, down U, left V 4, right off 8 -> 144+12.
    (RIGHT, (1, 4), False, True, 2, 1, 8, 8, (0, 0, 0, 0), 156),
    # 11 up to (0,4); sensor off. cell 4: up off 1, down V 2, left O 4, right off 8 -> 64+15.
    (UP, (0, 4), False, True, 2, 1, 9, 9, (0, 0, 0, 0), 79),
    # 12 down to (1,4), revisit; sensor (2,4) F. cell 9: up V 1, down F, left V 4, right 8 -> 157.
    (DOWN, (1, 4), False, False, 2, 2, 10, 9, (0, 1, 0, 0), 157),
    # 13 down to (2,4); sensor (3,4) F. cell 14: up V 1, down F, left U, right off 8 -> 224+9.
    (DOWN, (2, 4), False, True, 2, 2, 11, 10, (0, 1, 0, 0), 233),
    # 14 down to (3,4); sensor off. cell 19: up V 1, down off 2, left U, right off 8 -> 304+11.
    (DOWN, (3, 4), False, True, 2, 2, 12, 11, (0, 0, 0, 0), 315),
    # 15 left to (3,3); sensor (3,2) F. cell 18: up U, down off 2, left F, right V 8 -> 288+10.
    (LEFT, (3, 3), False, True, 2, 2, 13, 12, (0, 0, 1, 0), 298),
    # 16 up: (2,3) is an obstacle -> bump, now known O: bit 1 added -> 299.
    (UP, (3, 3), True, False, 3, 2, 13, 12, (0, 0, 1, 0), 299),
    # 17 left to (3,2); sensor (3,1) F. cell 17: up (2,2) F (sensed at step 8), down off 2,
    #   left F, right V 8 -> 272+10; two free unvisited neighbours.
    (LEFT, (3, 2), False, True, 3, 2, 14, 13, (1, 0, 1, 0), 282),
    # 18 up to (2,2); sensor (1,2) V (stays visited). cell 12: up V 1, down V 2, left U,
    #   right O 8 -> 192+11.
    (UP, (2, 2), False, True, 3, 2, 15, 14, (0, 0, 0, 0), 203),
    # 19 left to (2,1); sensor (2,0) V. cell 11: up O 1, down F, left V 4, right V 8 -> 176+13.
    #   n_visited 15: 15/16 = 0.9375 >= 0.9 (14/16 = 0.875 was not) -> t90 = 19.
    (LEFT, (2, 1), False, True, 3, 2, 16, 15, (0, 1, 0, 0), 189),
    # 20 down to (3,1): 16/16 = full coverage -> t99 = 20, terminated. cell 16: up V 1,
    #   down off 2, left O 4, right V 8 -> 256+15.
    (DOWN, (3, 1), False, True, 3, 2, 17, 16, (0, 0, 0, 0), 271),
]

# Known map (cell codes) after step 6 and step 8 with sensor_range 1 (see the walk comments).
KNOWN_6 = [
    [V, V, F, U, U],
    [V, O, U, U, U],
    [V, U, U, U, U],
    [O, U, U, U, U],
]
KNOWN_8 = [
    [V, V, V, O, U],
    [V, O, V, U, U],
    [V, U, F, U, U],
    [O, U, U, U, U],
]


def _act(env, td, action):
    """One env step with ``action`` (int or list); returns the "next" TensorDict."""
    a = torch.as_tensor(action, dtype=torch.long, device=env.device).reshape(env.batch_size)
    # exclude("next") keeps each returned "next" TensorDict from nesting the following steps.
    return env.step(td.exclude("next").set("action", a))["next"]


def _item(td, key):
    return td[key].reshape(-1)[0].item()


def _assert_td_equal(a, b, float_tol=0.0):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a[key].cpu(), b[key].cpu()
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=float_tol, atol=float_tol, msg=f"key {key}")
        else:
            assert torch.equal(x, y), f"key {key} differs"


# ----------------------------------------------------------------------------------------------
# 1. Specs
# ----------------------------------------------------------------------------------------------

EXTRAS = dict(
    include_known_map=True,
    sensor_range=3,
    dynamic_obstacles=2,
    high_cost_density=0.2,
    state_encoding="position_neighbours",
)


SPEC_CASES = [
    (source, batch_size, extras)
    for source in ("file", "random", "random_mixed")
    for batch_size in ((), (1,), (16,))
    for extras in (False, True)
    # the fixed-size random source at 16 robots adds nothing the mixed one does not test
    if not (source == "random" and batch_size == (16,))
]


@pytest.mark.parametrize("source, batch_size, extras", SPEC_CASES, ids=lambda v: str(v))
def test_check_env_specs(source, batch_size, extras):
    src = {
        "file": MAP_FILE,
        "random": RandomMaps(12, 12, 0.2),
        "random_mixed": RandomMaps((8, 16), (8, 16), 0.2),
    }[source]
    env = CoverageEnv(src, batch_size=batch_size, seed=3, **(EXTRAS if extras else {}))
    check_env_specs(env, seed=5)
    td = env.reset()
    assert td["observation"].shape == (*batch_size, env.n_channels, 11, 11)
    assert td["observation"].dtype == torch.uint8
    assert td["position"].shape == (*batch_size, 2)
    assert td["state"].shape == batch_size
    if extras:
        assert td["known_map"].shape == (*batch_size, env.H, env.W)
        assert td["known_map"].dtype == torch.int8


def test_map_file_geometry():
    # random-32-32-20 has 819 free cells (test_maps counts them from the text); the coverable
    # part is the base's component, so n_free <= 819 and equals env.coverable's size.
    env = CoverageEnv(MAP_FILE, seed=0)
    td = env.reset()
    assert (env.H, env.W) == (32, 32)
    assert _item(td, "n_free") == int(env.coverable.sum()) <= 819
    assert env.n_states == 32 * 32


# ----------------------------------------------------------------------------------------------
# 2. A scripted walk, worked out by hand
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["position", "position_neighbours"])
def test_scripted_walk(encoding):
    env = CoverageEnv(GRID, start=BASE, energy_budget=100, include_known_map=True, state_encoding=encoding)
    assert env.n_states == 20 * (16 if encoding == "position_neighbours" else 1)
    td = env.reset()
    assert td["position"].tolist() == [1, 0]
    assert td["base"].tolist() == [1, 0]
    assert _item(td, "n_free") == N_FREE
    assert _item(td, "n_visited") == 1
    assert _item(td, "coverage") == pytest.approx(1 / 16)
    assert _item(td, "t90") == -1 and _item(td, "t99") == -1
    assert td["free_unvisited"].tolist() == [True, False, False, False]
    assert _item(td, "state") == (84 if encoding == "position_neighbours" else 5)
    assert _item(td, "battery") == pytest.approx(1.0)
    assert td["known_map"].tolist() == [[F, U, U, U, U], [V, U, U, U, U], [U] * 5, [U] * 5]
    assert not _item(td, "done")

    for k, (a, pos, bump, new, bumps, revs, path, nvis, fu, nstate) in enumerate(WALK, start=1):
        td = _act(env, td, a)
        assert td["position"].tolist() == list(pos), k
        assert _item(td, "bump") is bump, k
        assert _item(td, "new_cell") is new, k
        assert _item(td, "bumps") == bumps, k
        assert _item(td, "revisits") == revs, k
        assert _item(td, "path_length") == path, k
        assert _item(td, "n_visited") == nvis, k
        assert _item(td, "step_count") == k
        assert _item(td, "coverage") == pytest.approx(nvis / 16)
        assert td["free_unvisited"].tolist() == [bool(x) for x in fu], k
        r, c = pos
        expected_state = nstate if encoding == "position_neighbours" else r * 5 + c
        assert _item(td, "state") == expected_state, k
        # Every action costs 1 of the 100 units: energy 100 - k, battery (100 - k) / 100.
        assert _item(td, "energy") == pytest.approx(100 - k)
        assert _item(td, "battery") == pytest.approx((100 - k) / 100)
        assert _item(td, "energy_used") == pytest.approx(k / 100)
        assert _item(td, "at_base") is (pos == BASE)
        assert _item(td, "t90") == (19 if k >= 19 else -1), k
        assert _item(td, "t99") == (20 if k >= 20 else -1), k
        # docs/spec.md#rewards: the coverage term is paid only on entering a never-visited cell.
        if not new:
            assert _item(td, "r_coverage") == 0.0
        else:
            assert _item(td, "r_coverage") > 0.0
        assert bool(_item(td, "terminated")) is (k == 20), k
        assert _item(td, "done") is (k == 20)
        assert not _item(td, "truncated")
        if k == 6:
            assert td["known_map"].tolist() == KNOWN_6
        if k == 8:
            assert td["known_map"].tolist() == KNOWN_8
    # At the end every free cell is visited and every obstacle has been bumped or sensed:
    # (1,1) bump 1, (3,0) sensed step 2, (0,3) sensed step 7, (2,3) bump 16.
    expected = np.where(GRID, O, V).tolist()
    assert td["known_map"].tolist() == expected
    assert _item(td, "coverage") == 1.0


@pytest.mark.parametrize("sensor_range", [2, 3])
def test_sensor_range_reveals_further_but_stops_at_obstacles(sensor_range):
    # Same walk. With range >= 2 the differences up to step 8 are:
    # - step 6 at (0,1) heading right: (0,2) F, then (0,3) O -> the sensor stops there, so (0,4)
    #   (free, 3 cells ahead) stays UNKNOWN even with range 3.
    # - step 8 at (1,2) heading down: (2,2) F, (3,2) F; with range 3 the next cell is off the map.
    # Every other sensing of steps 0-8 hits an obstacle or the edge after at most one cell.
    env = CoverageEnv(GRID, start=BASE, energy_budget=100, include_known_map=True, sensor_range=sensor_range)
    td = env.reset()
    k6 = [row[:] for row in KNOWN_6]
    k6[0][3] = O
    k8 = [row[:] for row in KNOWN_8]
    k8[3][2] = F
    for k, step in enumerate(WALK[:8], start=1):
        td = _act(env, td, step[0])
        assert td["position"].tolist() == list(step[1])
        if k == 6:
            assert td["known_map"].tolist() == k6
            assert td["known_map"][0, 4].item() == U
        if k == 8:
            assert td["known_map"].tolist() == k8


def test_default_budget_and_horizon():
    # energy_budget None -> budget_factor (3) * n_free (16) = 48 units; max_steps None -> 2 * 48.
    env = CoverageEnv(GRID, start=BASE)
    td = env.reset()
    td = _act(env, td, RIGHT)  # a bump costs 1: 47 / 48
    assert _item(td, "energy") == 47.0
    assert _item(td, "battery") == pytest.approx(47 / 48)
    # step fraction plane: 1 / 96 * 255 = 2.656 -> 3
    i = observation_channels((1, 3, 9), True).index("step_fraction")
    assert td["observation"][i].unique().tolist() == [3]


def test_empty_battery_terminates():
    # Budget 3: bump (1,1) -> 2 units, down -> 1, up -> 0: terminated by the empty battery,
    # with only 2 of 16 cells covered.
    env = CoverageEnv(GRID, start=BASE, energy_budget=3)
    td = env.reset()
    for k, a in enumerate([RIGHT, DOWN, UP], start=1):
        td = _act(env, td, a)
        assert _item(td, "energy") == 3 - k
        assert _item(td, "battery") == pytest.approx((3 - k) / 3)
        assert bool(_item(td, "terminated")) is (k == 3)
        assert not _item(td, "truncated")
    assert _item(td, "coverage") == pytest.approx(2 / 16)
    assert _item(td, "done")


def test_truncation_at_max_steps():
    # max_steps 4 with a large budget: steps 1-3 run on, step 4 is truncated (not terminated).
    env = CoverageEnv(GRID, start=BASE, energy_budget=100, max_steps=4)
    td = env.reset()
    for k, step in enumerate(WALK[:4], start=1):
        td = _act(env, td, step[0])
        assert bool(_item(td, "truncated")) is (k == 4)
        assert not _item(td, "terminated")
        assert bool(_item(td, "done")) is (k == 4)


@pytest.mark.parametrize("return_to_base", [False, True])
def test_return_to_base(return_to_base):
    # Corridor 1 x 3, base (0,0). right, right: every cell visited at step 2 at (0,2), away from
    # the base. Without return_to_base that ends the episode; with it, the robot must walk
    # back: left (revisit) -> (0,1), left -> (0,0) = base -> terminated at step 4.
    env = CoverageEnv(np.zeros((1, 3), bool), start=(0, 0), energy_budget=100, return_to_base=return_to_base)
    td = env.reset()
    expected = [((0, 1), 2 / 3, False), ((0, 2), 1.0, not return_to_base), ((0, 1), 1.0, False),
                ((0, 0), 1.0, return_to_base)]
    for k, (a, (pos, cov, term)) in enumerate(zip([RIGHT, RIGHT, LEFT, LEFT], expected), start=1):
        td = _act(env, td, a)
        assert td["position"].tolist() == list(pos)
        assert _item(td, "coverage") == pytest.approx(cov)
        assert bool(_item(td, "terminated")) is term, k
        assert _item(td, "at_base") is (pos == (0, 0))
        if term:
            break
    assert _item(td, "step_count") == (4 if return_to_base else 2)


def test_terrain_cost_explicit():
    # Corridor 1 x 4, costs [1, 3, 1, 1], budget 10. Entering a cell drains its cost; a bump 1.
    #   right -> (0,1) cost 3: 10 - 3 = 7
    #   left  -> (0,0) cost 1: 6
    #   up    -> bump (off map): 5
    #   right -> (0,1) cost 3: 2
    #   right -> (0,2) cost 1: 1
    env = CoverageEnv(np.zeros((1, 4), bool), start=(0, 0), energy_budget=10,
                      terrain_cost=np.array([[1.0, 3.0, 1.0, 1.0]]))
    td = env.reset()
    for a, energy in zip([RIGHT, LEFT, UP, RIGHT, RIGHT], [7, 6, 5, 2, 1]):
        td = _act(env, td, a)
        assert _item(td, "energy") == energy
        assert _item(td, "battery") == pytest.approx(energy / 10)
        assert not _item(td, "terminated")


def test_terrain_cost_drains_to_zero():
    # Budget 2, first move into a cost-3 cell: 2 - 3 clamps to 0 -> battery 0, terminated.
    env = CoverageEnv(np.zeros((1, 3), bool), start=(0, 0), energy_budget=2,
                      terrain_cost=np.array([[1.0, 3.0, 1.0]]))
    td = env.reset()
    td = _act(env, td, RIGHT)
    assert _item(td, "energy") == 0.0
    assert _item(td, "battery") == 0.0
    assert _item(td, "terminated")


def test_high_cost_density_one_makes_every_free_cell_expensive():
    # high_cost_density 1: every free cell costs high_cost = 2. Corridor 1 x 3, budget 10:
    # right -> 8, up (bump, always 1) -> 7, right -> 5.
    env = CoverageEnv(np.zeros((1, 3), bool), start=(0, 0), energy_budget=10, high_cost_density=1.0,
                      high_cost=2.0)
    td = env.reset()
    for a, energy in zip([RIGHT, UP, RIGHT], [8, 7, 5]):
        td = _act(env, td, a)
        assert _item(td, "energy") == energy


# ----------------------------------------------------------------------------------------------
# 3. Partial reset and batch independence
# ----------------------------------------------------------------------------------------------


def test_partial_reset_only_resets_masked_env():
    env = CoverageEnv(GRID, batch_size=(3,), start=BASE, energy_budget=100, include_known_map=True)
    td0 = env.reset()
    td = _act(env, td0, [DOWN, UP, DOWN])  # -> (2,0), (0,0), (2,0)
    td = _act(env, td, [DOWN, UP, RIGHT])  # -> (2,0) bump, (0,0) bump, (2,1)
    assert td["position"].tolist() == [[2, 0], [0, 0], [2, 1]]
    before = td.clone()
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    out = env.reset(td)
    # env 1 is back at the start; envs 0 and 2 keep everything.
    assert out["position"].tolist() == [[2, 0], [1, 0], [2, 1]]
    assert out["step_count"].flatten().tolist() == [2, 0, 2]
    assert out["n_visited"].flatten().tolist() == [2, 1, 3]
    assert out["energy"].flatten().tolist() == [98.0, 100.0, 98.0]
    for key in ("known_map", "observation", "bumps", "path_length"):
        assert torch.equal(out[key][1], td0[key][1]), key
        assert torch.equal(out[key][0], before[key][0]), key
        assert torch.equal(out[key][2], before[key][2]), key
    # The env's internal state agrees with what reset returned: step everyone left once.
    nxt = _act(env, out, [LEFT, LEFT, LEFT])
    # env 0: (2,0) left off-map -> stays; env 1: (1,0) left off-map -> stays;
    # env 2: (2,1) left -> (2,0), a revisit.
    assert nxt["position"].tolist() == [[2, 0], [1, 0], [2, 0]]
    assert nxt["step_count"].flatten().tolist() == [3, 1, 3]
    assert nxt["bumps"].flatten().tolist() == [2, 1, 0]
    assert nxt["revisits"].flatten().tolist() == [0, 0, 1]


def test_partial_reset_draws_a_new_random_map_only_where_masked():
    env = CoverageEnv(RandomMaps(10, 10, 0.2), batch_size=(3,), seed=0)
    td = env.reset()
    maps_before, base_before = env.true_map.clone(), env.base.clone()
    td = _act(env, td, [0, 1, 2])
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    env.reset(td)
    assert torch.equal(env.true_map[[0, 2]], maps_before[[0, 2]])
    assert torch.equal(env.base[[0, 2]], base_before[[0, 2]])
    assert not torch.equal(env.true_map[1], maps_before[1])


@pytest.mark.parametrize("partial", [False, True])
def test_reset_does_not_write_into_the_callers_action(partial):
    # The action tensor belongs to the caller (a policy output, a replay-buffer entry): a reset
    # must not change it. (Regression: the env used to keep the action tensor itself as its
    # heading buffer, so a reset's "heading = 0" zeroed the caller's stored actions.)
    env = CoverageEnv(GRID, batch_size=(3,), start=BASE, energy_budget=100)
    td = env.reset()
    action = torch.tensor([DOWN, RIGHT, LEFT])
    out = env.step(td.set("action", action))
    if partial:
        env.reset(out["next"].clone().set("_reset", torch.tensor([[True], [False], [True]])))
    else:
        env.reset()
    assert action.tolist() == [DOWN, RIGHT, LEFT]
    assert out["action"].tolist() == [DOWN, RIGHT, LEFT]


def test_step_and_maybe_reset_keeps_the_recorded_actions():
    # max_steps 3: every robot is truncated at step 3 and reset automatically; the transitions
    # recorded before must keep the actions that were taken.
    env = CoverageEnv(GRID, batch_size=(2,), start=BASE, energy_budget=100, max_steps=3)
    td = env.reset()
    actions = torch.tensor([[DOWN, RIGHT], [UP, DOWN], [RIGHT, LEFT], [DOWN, UP]])
    recorded = []
    for t in range(4):
        td.set("action", actions[t].clone())
        out, td = env.step_and_maybe_reset(td)
        recorded.append(out["action"].clone() if t == 3 else out["action"])
    assert torch.equal(torch.stack(recorded), actions)


def test_batched_robots_are_independent():
    g = torch.Generator().manual_seed(11)
    maps = RandomMaps(9, 12, 0.25).sample(4, g)
    maps[:, 0, 0] = False
    maps[:, 0, 1] = False  # keep the base (0,0) connected to something
    actions = torch.randint(0, 4, (15, 4), generator=torch.Generator().manual_seed(5))
    small_obs = dict(obs_crop=5, obs_scales=(1, 3))
    big = CoverageEnv(maps, batch_size=(4,), start=(0, 0), energy_budget=60, seed=1, **small_obs)
    big_tds = [big.reset()]
    for t in range(15):
        big_tds.append(_act(big, big_tds[-1], actions[t]))
    for k in range(4):
        one = CoverageEnv(maps[k : k + 1], batch_size=(1,), start=(0, 0), energy_budget=60, seed=2, **small_obs)
        td = one.reset()
        _assert_td_equal(td, big_tds[0][k : k + 1])
        for t in range(15):
            td = _act(one, td, actions[t, k : k + 1])
            _assert_td_equal(td, big_tds[t + 1][k : k + 1])


# ----------------------------------------------------------------------------------------------
# 4. Observation channels
# ----------------------------------------------------------------------------------------------


def test_observation_channel_names():
    assert observation_channels((1, 3), False) == [
        "s1/free", "s1/obstacle", "s1/visited", "s1/base", "s1/frontier",
        "s3/free", "s3/obstacle", "s3/visited", "s3/base", "battery", "step_fraction",
    ]
    env = CoverageEnv(GRID, start=BASE)
    assert env.channel_names == observation_channels((1, 3, 9), True)
    assert env.reset()["observation"].shape == (len(env.channel_names), 11, 11)


def test_observation_values_by_hand():
    # After the first 6 walk steps (robot at (0,1), base (1,0)) the robot knows (KNOWN_6):
    #   V (0,0) (0,1) (1,0) (2,0);  O (1,1) (3,0);  F (0,2);  everything else U.
    # Crop L = 5, so view pixel [i, j] is cell (0 - 2 + i, 1 - 2 + j) = (i - 2, j - 1).
    env = CoverageEnv(GRID, start=BASE, energy_budget=100, obs_crop=5, obs_scales=(1, 3), obs_global=True)
    td = env.reset()
    for step in WALK[:6]:
        td = _act(env, td, step[0])
    assert td["position"].tolist() == [0, 1]
    obs = td["observation"]
    ch = {name: obs[i] for i, name in enumerate(observation_channels((1, 3), True))}
    assert obs.shape == (16, 5, 5)  # 5 (s1) + 4 (s3) + 5 (global) + battery + step fraction

    # -- scale 1 (values 0 / 255) --
    # [2,2] = (0,1): visited (so known free), no unknown neighbour ((-1,1) off, (1,1) O,
    #   (0,0) V, (0,2) F) -> not a frontier.
    # [2,3] = (0,2): free, not visited, its neighbour (1,2) is U -> frontier.
    # [3,1] = (1,0): the base, visited; neighbours (0,0) V, (2,0) V, off, (1,1) O -> no frontier.
    # [4,1] = (2,0): visited; neighbour (2,1) U -> frontier.
    # [3,2] = (1,1): known obstacle.  [2,4] = (0,3): a true obstacle, but still unknown -> 0.
    # [4,3] = (2,2): unknown -> nothing.  Row 0 and 1 (cells of rows -2, -1) and [2,0] = (0,-1):
    #   off the map -> obstacle 255.
    expect = {
        "s1/free": {(2, 2): 255, (2, 3): 255, (3, 1): 255, (4, 1): 255, (3, 2): 0, (2, 4): 0, (4, 3): 0},
        "s1/obstacle": {(3, 2): 255, (2, 4): 0, (4, 3): 0, (2, 2): 0, (2, 0): 255, (0, 0): 255, (1, 3): 255},
        "s1/visited": {(2, 2): 255, (3, 1): 255, (4, 1): 255, (2, 3): 0, (3, 2): 0},
        "s1/base": {(3, 1): 255, (2, 2): 0, (4, 1): 0},
        "s1/frontier": {(2, 3): 255, (4, 1): 255, (2, 2): 0, (3, 1): 0, (4, 3): 0, (3, 2): 0},
    }
    for name, cells in expect.items():
        for (i, j), value in cells.items():
            assert ch[name][i, j].item() == value, (name, i, j)
    assert ch["s1/base"].sum().item() == 255
    assert (ch["s1/obstacle"][:2] == 255).all() and (ch["s1/free"][:2] == 0).all()

    # -- scale 3: world blocks (r // 3, c // 3); the robot's block (0,0) is the centre [2,2] and
    # view pixel [i, j] is block (i - 2, j - 2). The grid has ceil(4/3) x ceil(5/3) = 2 x 2 blocks.
    # Block (0,0) = rows 0-2, cols 0-2: V (0,0) (0,1) (1,0) (2,0), F (0,2), O (1,1), U (1,2) (2,1)
    #   (2,2): free 5/9 * 255 = 141.67 -> 142; obstacle 1/9 * 255 = 28.33 -> 28;
    #   visited 4/9 * 255 = 113.33 -> 113; the base (1,0) is in it -> 255.
    # Block (0,1) = rows 0-2, cols 3-5: col 5 lies outside the 5-wide grid -> 3 of its 9 cells
    #   count as obstacle; the 6 inside are unknown: obstacle 3/9 * 255 = 85, free 0.
    # Block (1,0) = rows 3-5, cols 0-2: 3 cells inside ((3,0) O, (3,1) U, (3,2) U) + 6 outside:
    #   obstacle (1 + 6)/9 * 255 = 198.33 -> 198.
    # Block (-1, 0) at [1,2]: entirely outside -> obstacle 255, free 0.
    assert ch["s3/free"][2, 2].item() == 142
    assert ch["s3/obstacle"][2, 2].item() == 28
    assert ch["s3/visited"][2, 2].item() == 113
    assert ch["s3/base"][2, 2].item() == 255 and ch["s3/base"].sum().item() == 255
    assert ch["s3/obstacle"][2, 3].item() == 85 and ch["s3/free"][2, 3].item() == 0
    assert ch["s3/obstacle"][3, 2].item() == 198
    assert ch["s3/obstacle"][1, 2].item() == 255 and ch["s3/free"][1, 2].item() == 0

    # -- global view: the 4 x 5 map fits a 5 x 5 view at scale ceil(5 / 5) = 1, so pixel [r, c]
    # is cell (r, c); row 4 is outside the map (obstacle).
    assert ch["global/robot"][0, 1].item() == 255 and ch["global/robot"].sum().item() == 255
    assert ch["global/base"][1, 0].item() == 255 and ch["global/base"].sum().item() == 255
    assert ch["global/obstacle"][1, 1].item() == 255 and ch["global/obstacle"][3, 0].item() == 255
    assert ch["global/obstacle"][0, 3].item() == 0  # not yet known
    assert (ch["global/obstacle"][4] == 255).all()
    assert ch["global/visited"].sum().item() == 4 * 255
    assert ch["global/free"].sum().item() == 5 * 255  # 4 visited + (0,2)

    # -- constant planes: battery 94 / 100 * 255 = 239.7 -> 240; steps 6 / 200 * 255 = 7.65 -> 8
    #   (max_steps = 2 * budget = 200).
    assert ch["battery"].unique().tolist() == [240]
    assert ch["step_fraction"].unique().tolist() == [8]


@pytest.mark.parametrize("dynamic", [0, 8])
def test_pooled_view_incremental_matches_from_scratch(dynamic):
    # The coarse views are kept up to date incrementally; after a random walk they must equal a
    # pool rebuilt from scratch from the known map. Dynamic obstacles make known cells flip
    # between FREE and OBSTACLE, the hardest case for the incremental bookkeeping.
    grid = MAP_FILE if not dynamic else np.zeros((8, 8), bool)
    env = CoverageEnv(grid, batch_size=(2,), seed=4, obs_crop=7, obs_scales=(1, 3, 5), energy_budget=500,
                      sensor_range=3, dynamic_obstacles=dynamic)
    td = env.reset()
    actions = torch.randint(0, 4, (150, 2), generator=torch.Generator().manual_seed(0))
    for t in range(150):
        td = _act(env, td, actions[t])
    assert not td["done"].any()
    known = env.known_map()
    for s, pool in env._pools.items():
        vis = known == VISITED
        scratch = env._pool_from_scratch(torch.where(vis, torch.full_like(known, FREE), known), vis, s)
        torch.testing.assert_close(pool, scratch, rtol=0, atol=0, msg=f"scale {s}")
    # What the robot knows is true: known free / visited cells are free; without dynamic
    # obstacles every known obstacle is a true one.
    assert not env.true_map[(known == FREE) | (known == VISITED)].any()
    if not dynamic:
        assert env.true_map[known == OBSTACLE].all()
        assert (known != UNKNOWN).sum() > 100  # the walk did reveal something


def test_mixed_size_padding_is_known_obstacle():
    # Module docstring: maps smaller than the batch's H x W are padded with out-of-map cells
    # "which the robot knows as obstacles from the start". Density 0 makes every in-map cell
    # free, so the padding is exactly the obstacle cells of the true map.
    env = CoverageEnv(RandomMaps((6, 12), (6, 12), 0.0), batch_size=(8,), seed=0, include_known_map=True)
    td = env.reset()
    pad = env.true_map
    assert pad.any(), "test needs at least one map smaller than 12 x 12"
    assert torch.equal(td["n_free"].flatten(), (~pad).flatten(1).sum(1))
    assert (td["known_map"][pad] == OBSTACLE).all()


# ----------------------------------------------------------------------------------------------
# 5. Seeding
# ----------------------------------------------------------------------------------------------


def _rollout(seed, steps=30, **kw):
    env = CoverageEnv(RandomMaps((8, 14), (8, 14), (0.1, 0.3)), batch_size=(4,), seed=seed, dynamic_obstacles=2,
                      high_cost_density=0.2, max_steps=10, obs_crop=5, obs_scales=(1, 3), **kw)
    g = torch.Generator().manual_seed(99)
    td = env.reset()
    tds = [td.clone()]
    for _ in range(steps):
        td.set("action", torch.randint(0, 4, (4,), generator=g))
        out, td = env.step_and_maybe_reset(td)
        tds.append(out.clone())
    return env, tds


def test_same_seed_same_rollout():
    _, a = _rollout(7)
    _, b = _rollout(7)
    assert len(a) == len(b)
    # max_steps 10 with 30 steps: the rollout crosses automatic resets.
    assert any(bool(t["next", "done"].any()) for t in a[1:])
    for x, y in zip(a, b):
        _assert_td_equal(x, y)


def test_different_seed_different_maps():
    e1 = CoverageEnv(RandomMaps((8, 14), (8, 14), 0.2), batch_size=(4,), seed=1)
    e2 = CoverageEnv(RandomMaps((8, 14), (8, 14), 0.2), batch_size=(4,), seed=2)
    t1, t2 = e1.reset(), e2.reset()
    assert not torch.equal(e1.true_map, e2.true_map)
    assert not torch.equal(t1["base"], t2["base"])
    # Reseeding an env with its first seed replays its first episode.
    e2.set_seed(1)
    t2 = e2.reset()
    assert torch.equal(e1.true_map, e2.true_map)
    assert torch.equal(t1["base"], t2["base"])


# ----------------------------------------------------------------------------------------------
# 6. Dynamic obstacles
# ----------------------------------------------------------------------------------------------


def test_dynamic_obstacles_avoid_robot_and_base():
    # A small observation (it is not under test here) keeps 300 steps cheap.
    env = CoverageEnv(np.zeros((6, 6), bool), batch_size=(4,), seed=0, dynamic_obstacles=5, max_steps=40,
                      obs_crop=3, obs_scales=(1,), obs_global=False)
    g = torch.Generator().manual_seed(1)
    td = env.reset()
    blocked_by_dynamic = 0
    for _ in range(300):
        a = torch.randint(0, 4, (4,), generator=g)
        pos, dyn = env._pos.clone(), env._dyn.clone()
        target = pos + torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]])[a]
        on_dyn = (dyn == target[:, None, :]).all(-1).any(-1)
        td.set("action", a)
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        # The robot never moves onto an obstacle: a move towards one is a bump.
        assert torch.equal(nxt["position"][on_dyn], pos[on_dyn])
        assert nxt["bump"].flatten()[on_dyn].all()
        blocked_by_dynamic += int(on_dyn.sum())
        # After the step no obstacle is on a robot (a robot reset just now is at its new base,
        # its "next" position is the old one) or on a base.
        live = ~nxt["done"].flatten()
        on_robot = (env._dyn == nxt["position"][:, None, :]).all(-1).any(-1)
        assert not (on_robot & live).any()
        for p in (env._pos, env._base):
            assert not (env._dyn == p[:, None, :]).all(-1).any(), p
        assert not env.true_map[torch.arange(4)[:, None], env._dyn[..., 0], env._dyn[..., 1]].any()
    assert blocked_by_dynamic > 0, "test needs some moves towards a dynamic obstacle"


# ----------------------------------------------------------------------------------------------
# 7. Device
# ----------------------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    # No dynamic obstacles: they draw from a device generator, whose stream differs per device.
    # Maps, bases and terrain come from CPU generators, so the whole rollout must agree.
    kw = dict(batch_size=(4,), seed=3, high_cost_density=0.2, include_known_map=True,
              state_encoding="position_neighbours", max_steps=30)
    src = RandomMaps((8, 16), (8, 16), 0.2)
    cpu, gpu = CoverageEnv(src, device="cpu", **kw), CoverageEnv(src, device="cuda", **kw)
    actions = torch.randint(0, 4, (80, 4), generator=torch.Generator().manual_seed(0))
    tc, tg = cpu.reset(), gpu.reset()
    assert tg["observation"].device.type == "cuda"
    _assert_td_equal(tc, tg, float_tol=1e-6)
    for t in range(80):
        tc.set("action", actions[t])
        tg.set("action", actions[t].cuda())
        oc, tc = cpu.step_and_maybe_reset(tc)
        og, tg = gpu.step_and_maybe_reset(tg)
        _assert_td_equal(oc, og, float_tol=1e-5)
