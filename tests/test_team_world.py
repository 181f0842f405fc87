"""The team world (permqn.world.team): K = 1 is the world itself, the occupancy rule, shared and
limited communication, and the team's episode end."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from permqn.common.errors import InputError
from permqn.common.maps import RandomMaps, load_map
from permqn.world.cells import DOCK, VISITED
from permqn.world.core import World
from permqn.world.missions import MissionRules
from permqn.world.team import MAX_ROBOTS, TeamWorld, comm_groups, team_bases

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def _reset(world, grids, seed, team=False):
    n = grids.shape[0]
    args = (torch.arange(n), grids, torch.ones_like(grids), "m", np.random.default_rng(seed),
            torch.Generator().manual_seed(seed))
    if team:
        return world.reset(*args)
    world.reset(*args)
    return world.sense_after_reset(torch.arange(n))


def _state(world):
    return {k: v.clone() for k, v in vars(world).items() if isinstance(v, torch.Tensor)}


def _same(a, b, what):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{what}: {k} differs"


MAP_FILES = ["permqn/data/maps/random-32-32-20.map", "permqn/data/maps/empty-32-32.map"]
OPTIONS = [
    {},
    dict(return_to_base=True, rules=MissionRules(dock=True, return_to_base=True)),
    dict(rules=MissionRules(recharge=2, charge_steps=3), budget_factor=0.3),
    dict(dynamic_obstacles=3),
    dict(sensor_range=3, budget_factor=(0.5, 2.0)),
]


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("options", OPTIONS)
@pytest.mark.parametrize("map_file,seed,batch", [(MAP_FILES[0], 0, 3), (MAP_FILES[1], 1, 2), ("random", 2, 4)])
def test_one_robot_is_the_world_step_by_step(map_file, seed, batch, options, fused):
    if map_file == "random":
        grids = RandomMaps(20, 24, 0.25).sample(batch, torch.Generator().manual_seed(seed))
    else:
        grids = torch.as_tensor(load_map(map_file)).expand(batch, -1, -1).clone()
    H, W = grids.shape[-2:]
    world = World(batch, H, W, device="cpu", **options)
    team = TeamWorld(batch, 1, H, W, device="cpu", **options)
    if not fused:  # the torch path of the world, forced on the CPU
        world.fused = team.world.fused = False
    s1, s2 = _reset(world, grids, seed), _reset(team, grids, seed, team=True)
    for a, b in zip(s1, s2):
        assert torch.equal(a, b)
    _same(_state(world), _state(team.world), "reset")
    n_act = world.rules.n_actions
    gen = torch.Generator().manual_seed(seed + 10)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for t in range(150):
        a = torch.randint(0, n_act, (batch,), generator=gen)
        e1 = world.step(a, g1)
        e2 = team.step(a.view(batch, 1), g2).rows
        for f in dataclasses.fields(e1):
            assert torch.equal(getattr(e1, f.name), getattr(e2, f.name)), f"step {t}: event {f.name}"
        _same(_state(world), _state(team.world), f"step {t}")
        o1, o2 = world.outcome(), team.outcome()
        for f in dataclasses.fields(o1):
            assert torch.equal(getattr(o1, f.name), getattr(o2.robots, f.name))
        assert torch.equal(o1.terminated, o2.terminated) and torch.equal(o1.truncated, o2.truncated)
        if bool((o1.terminated | o1.truncated).all()):
            break


# ---------------------------------------------------------------------------------------------
# hand-made maps
# ---------------------------------------------------------------------------------------------


def corridor(width=7):
    """A 3 x width map whose middle row is free."""
    g = torch.ones(1, 3, width, dtype=torch.bool)
    g[0, 1] = False
    return g


def room(h=5, w=5):
    return torch.zeros(1, h, w, dtype=torch.bool)


def make(grids, K, start, **kw):
    tw = TeamWorld(1, K, grids.shape[1], grids.shape[2], device="cpu", start=start, **kw)
    _reset(tw, grids, 0, team=True)
    return tw


def cells(tw):
    return [tuple(p) for p in tw.pos[0].tolist()]


def test_team_bases_nearest_free_cells_in_action_order():
    free = ~room(5, 5)[0].numpy()
    assert team_bases(free, (2, 2), 5) == [(2, 2), (1, 2), (3, 2), (2, 1), (2, 3)]
    with pytest.raises(InputError, match="robots"):
        team_bases(~corridor(3)[0].numpy(), (1, 1), 4)


def test_follow_the_leader_moves_but_moving_into_a_later_robot_is_blocked():
    tw = make(corridor(), 2, (1, 2))
    assert cells(tw) == [(1, 2), (1, 1)]
    e0 = tw.world.energy.clone()
    # robot 0 moves into robot 1's cell before robot 1 leaves it: blocked; robot 1 moves on
    ev = tw.step(torch.tensor([[LEFT, LEFT]]))
    assert cells(tw) == [(1, 2), (1, 0)]
    assert ev.robot_blocked.tolist() == [[True, False]]
    assert ev.rows.bump.tolist() == [True, False]
    assert tw.world.energy.tolist() == (e0 - 1).tolist()  # a blocked move costs like a bump
    assert tw.robot_blocks.tolist() == [[1, 0]]
    # the blocking cell is not recorded as an obstacle (it is known free and visited)
    assert tw.known_map()[0, 0, 1, 1] == VISITED
    # robot 1 follows robot 0 into the cell robot 0 just left: allowed (robot 0 moved first)
    tw.step(torch.tensor([[RIGHT, RIGHT]]))
    assert cells(tw) == [(1, 3), (1, 1)]
    # robot 0 takes (1, 2) first, so robot 1's move there is blocked
    ev = tw.step(torch.tensor([[LEFT, RIGHT]]))
    assert cells(tw) == [(1, 2), (1, 1)] and ev.robot_blocked.tolist() == [[False, True]]


def test_swaps_are_blocked():
    tw = make(corridor(), 2, (1, 2))
    ev = tw.step(torch.tensor([[LEFT, RIGHT]]))  # robot 0 -> (1, 1), robot 1 -> (1, 2): a swap
    assert cells(tw) == [(1, 2), (1, 1)]
    assert ev.robot_blocked.tolist() == [[True, True]]
    known = tw.known_map()[0]
    assert (known[:, 1, 1:3] == VISITED).all()  # neither cell is taken for an obstacle


def test_two_robots_into_one_cell_the_earlier_gets_it():
    tw = make(room(), 3, (2, 2))
    assert cells(tw) == [(2, 2), (1, 2), (3, 2)]
    ev = tw.step(torch.tensor([[LEFT, DOWN, UP]]))  # robot 0 leaves (2, 2); robots 1 and 2 both want it
    assert cells(tw) == [(2, 1), (2, 2), (3, 2)]
    assert ev.robot_blocked.tolist() == [[False, False, True]]
    assert tw.known_map()[0, 2, 2, 2] == VISITED


@pytest.mark.parametrize("fused", [True, False])
def test_robots_never_share_a_cell_on_random_walks(fused):
    g = RandomMaps(12, 12, 0.2).sample(3, torch.Generator().manual_seed(3))
    for K in (2, 5, 16):
        tw = TeamWorld(3, K, 12, 12, device="cpu")
        tw.world.fused = tw.world.fused and fused
        tw.fused_resolve = tw.fused_resolve and fused
        _reset(tw, g, 1, team=True)
        gen = torch.Generator().manual_seed(K)
        for _ in range(60):
            tw.step(torch.randint(0, 4, (3, K), generator=gen))
            for b in range(3):
                p = tw.pos[b].tolist()
                assert len({tuple(x) for x in p}) == K
                assert not tw.world.obstacle[b * K, tw.pos[b, :, 0], tw.pos[b, :, 1]].any()
            # full communication: one known map per team, and no robot cell is a known obstacle
            known = tw.known_map()
            assert (known == known[:, :1]).all()
            assert (known[torch.arange(3)[:, None], 0, tw.pos[..., 0], tw.pos[..., 1]] == VISITED).all()


@pytest.mark.parametrize("fused", [True, False])
def test_full_communication_shares_every_discovery(fused):
    tw = make(corridor(9), 2, (1, 4))
    tw.world.fused = tw.world.fused and fused
    tw.fused_resolve = tw.fused_resolve and fused
    assert cells(tw) == [(1, 4), (1, 3)]
    tw.step(torch.tensor([[RIGHT, LEFT]]))
    tw.step(torch.tensor([[RIGHT, LEFT]]))
    known = tw.known_map()[0]
    assert torch.equal(known[0], known[1])
    assert known[0, 1, 6] == VISITED and known[0, 1, 1] == VISITED  # each robot's cells, in both maps
    assert tw.team_n.item() == 6 and tw.world.n_visited.tolist() == [6, 6]


def test_limited_communication_discoveries_arrive_when_robots_meet():
    g = corridor(13)
    tw = make(g, 2, (1, 6), comm_range=2)
    assert cells(tw) == [(1, 6), (1, 5)]
    for _ in range(3):  # apart: robot 0 goes right, robot 1 left
        tw.step(torch.tensor([[RIGHT, LEFT]]))
    assert cells(tw) == [(1, 9), (1, 2)]
    known = tw.known_map()[0]
    assert known[0, 1, 9] == VISITED and known[1, 1, 9] != VISITED  # robot 1 does not know yet
    assert known[1, 1, 2] == VISITED and known[0, 1, 2] != VISITED
    assert tw.team_n.item() == 8  # the union coverage counts both
    for _ in range(2):  # come back: at distance 7 - 4 = 3, out of range
        tw.step(torch.tensor([[LEFT, RIGHT]]))
    known = tw.known_map()[0]
    assert known[1, 1, 9] != VISITED
    tw.step(torch.tensor([[LEFT, RIGHT]]))  # distance 1: in range, the maps merge
    known = tw.known_map()[0]
    assert torch.equal(known[0], known[1])
    assert known[1, 1, 9] == VISITED and known[0, 1, 2] == VISITED


def test_comm_groups_relay_through_robots_in_range():
    pos = torch.tensor([[[0, 0], [0, 2], [0, 4], [0, 9]]])
    g = comm_groups(pos, 2)[0]
    assert g[0, 2] and g[2, 0] and not g[0, 3] and g[3, 3]


def test_the_team_is_done_when_the_union_coverage_is_complete():
    tw = make(corridor(5), 2, (1, 2))  # free cells (1, 0) .. (1, 4); robots at (1, 2) and (1, 1)
    assert tw.team_n.item() == 2
    tw.step(torch.tensor([[RIGHT, LEFT]]))
    assert not tw.outcome().terminated.item()
    ev = tw.step(torch.tensor([[RIGHT, LEFT]]))  # robot 1 at the left end, robot 0 at (1, 4)
    o = tw.outcome()
    assert tw.team_n.item() == 5 and o.full.item() and o.terminated.item() and o.success.item()
    assert tw.makespan.item() == 2
    assert ev.team_new.tolist() == [[True, False]]


def test_an_out_robot_is_frozen_and_the_others_go_on():
    tw = make(corridor(9), 2, (1, 4), energy_budget=2.0)
    tw.step(torch.tensor([[UP, LEFT]]))  # robot 0 bumps, robot 1 moves
    tw.step(torch.tensor([[UP, LEFT]]))  # both batteries empty now
    assert tw.out.tolist() == [[True, True]] and tw.outcome().terminated.item()
    tw = make(corridor(9), 2, (1, 4), rules=MissionRules(dock=True, return_to_base=True), energy_budget=20.0)
    ev = tw.step(torch.tensor([[DOCK, LEFT]]))  # robot 0 docks at its base: its episode ends
    assert tw.out.tolist() == [[True, False]] and not tw.outcome().terminated.item()
    before = {k: getattr(tw.world, k).clone() for k in ("energy", "steps", "bumps", "path")}
    ev = tw.step(torch.tensor([[RIGHT, LEFT]]))
    assert cells(tw)[0] == (1, 4) and not ev.rows.moved[0] and not ev.rows.bump[0]
    for k, v in before.items():
        assert getattr(tw.world, k)[0] == v[0], k
    assert tw.world.steps[1] == 2


def test_bad_robot_counts():
    for K in (0, MAX_ROBOTS + 1, 2.5):
        with pytest.raises(InputError, match="robots"):
            TeamWorld(1, K, 4, 4, device="cpu")


@pytest.mark.parametrize("K", [2, 5])
def test_a_team_shares_its_moving_obstacles(K):  # (moving obstacles take the world's torch path)
    g = RandomMaps(12, 12, 0.1).sample(3, torch.Generator().manual_seed(2))
    tw = TeamWorld(3, K, 12, 12, device="cpu", dynamic_obstacles=4)
    _reset(tw, g, 0, team=True)
    gen, walk = torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)
    for _ in range(80):
        dyn = tw.world.dyn.view(3, K, 4, 2)
        assert (dyn == dyn[:, :1]).all()  # one set per team
        on_robot = (dyn[:, 0, None, :, :] == tw.pos[:, :, None, :]).all(-1)
        on_base = (dyn[:, 0, None, :, :] == tw.base[:, :, None, :]).all(-1)
        assert not on_robot.any() and not on_base.any()
        tw.step(torch.randint(0, 4, (3, K), generator=gen), walk)
        known = tw.known_map()
        assert (known == known[:, :1]).all()
        for b in range(3):
            assert len({tuple(x) for x in tw.pos[b].tolist()}) == K


@pytest.mark.parametrize("comm_range", [0, 2, 5])
def test_limited_communication_equals_merging_whole_maps_every_step(comm_range):
    """The incremental merge (news within groups, whole maps when a group gains a member) gives
    the maps that merging every group's whole maps after every step gives."""
    from permqn.world.team import comm_groups

    g = RandomMaps(14, 14, 0.2).sample(2, torch.Generator().manual_seed(5))
    a = TeamWorld(2, 4, 14, 14, device="cpu", comm_range=comm_range, sensor_range=2)
    b = TeamWorld(2, 4, 14, 14, device="cpu", comm_range=comm_range, sensor_range=2)
    b._merge_touched = lambda cells, groups=None: None  # the reference: whole maps only, every step
    _reset(a, g, 3, team=True)
    _reset(b, g, 3, team=True)
    gen = torch.Generator().manual_seed(0)
    merged = 0
    for _ in range(120):
        act = torch.randint(0, 4, (2, 4), generator=gen)
        a.step(act)
        b.step(act)
        b._merge_groups(torch.arange(2), comm_groups(b.pos, comm_range))
        merged += int((comm_groups(b.pos, comm_range).flatten(1).sum(1) > 4).sum())
        assert torch.equal(a.known_map(), b.known_map())
        assert torch.equal(a.world.visited, b.world.visited)
    assert comm_range == 0 or merged > 0  # groups did form


@pytest.mark.parametrize("K", [2, 3, 8])
def test_compiled_and_torch_occupancy_rule_agree(K):
    """kernels.team_resolve and the torch loop give the same cells and blocked moves, on crowded
    random inputs (targets onto each other's cells, swaps, shared targets)."""
    from permqn.world import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba off")
    tw = TeamWorld(50, K, 4, 4, device="cpu")
    gen = torch.Generator().manual_seed(K)
    for _ in range(20):
        pos = torch.stack([torch.randperm(16, generator=gen)[:K] for _ in range(50)])
        pos = torch.stack([pos // 4, pos % 4], -1)
        target = (pos + torch.randint(-1, 2, (50, K, 2), generator=gen)).clamp(0, 3)
        wants = torch.rand(50, K, generator=gen) < 0.8
        tw.fused_resolve = True
        a = tw._resolve(pos, target, wants)
        tw.fused_resolve = False
        b = tw._resolve(pos, target, wants)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def _team_state(tw):
    """Every state tensor of a team world and of its world (clones), the team's known map and the
    world's rows both brought up to date first."""
    tw.sync_rows()
    if tw.team_known is not None:
        tw._sync_maps()
    out = {f"team.{k}": v.clone() for k, v in vars(tw).items() if isinstance(v, torch.Tensor)}
    out.update({f"world.{k}": v for k, v in _state(tw.world).items()})
    return out


@pytest.mark.parametrize("options", [dict(budget_factor=0.8), dict(sensor_range=3, budget_factor=(0.3, 1.5)),
                                     dict(return_to_base=True, budget_factor=0.5, high_cost_density=0.3)])
@pytest.mark.parametrize("K", [2, 5, 16])
def test_compiled_and_torch_team_step_agree_step_by_step(K, options):
    """kernels.team_step (full communication, the world fused) and the torch ops give the same state,
    events and outcome after every step of crowded random walks, robots going out on the way (small
    budgets) and teams finishing (a small map)."""
    from permqn.world import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba off")
    B = 3
    grids = RandomMaps(10, 12, 0.2).sample(B, torch.Generator().manual_seed(K))
    fused, plain = (TeamWorld(B, K, 10, 12, device="cpu", **options) for _ in range(2))
    assert fused.world.fused and fused.fused_resolve
    plain.world.fused = plain.fused_resolve = False
    for tw in (fused, plain):
        _reset(tw, grids, K, team=True)
    _same(_team_state(fused), _team_state(plain), "reset")
    gen = torch.Generator().manual_seed(K + 1)
    saw_out = False
    for t in range(120):
        a = torch.randint(0, 4, (B, K), generator=gen)
        e1, e2 = fused.step(a), plain.step(a)
        for f in dataclasses.fields(e1.rows):
            assert torch.equal(getattr(e1.rows, f.name), getattr(e2.rows, f.name)), f"step {t}: event {f.name}"
        assert torch.equal(e1.robot_blocked, e2.robot_blocked) and torch.equal(e1.team_new, e2.team_new)
        _same(_team_state(fused), _team_state(plain), f"step {t}")
        o1, o2 = fused.outcome(), plain.outcome()
        for f in ("full", "success", "terminated", "truncated"):
            assert torch.equal(getattr(o1, f), getattr(o2, f)), f"step {t}: outcome {f}"
        for f in dataclasses.fields(o1.robots):
            assert torch.equal(getattr(o1.robots, f.name), getattr(o2.robots, f.name)), f"step {t}: robots {f.name}"
        saw_out |= bool(fused.out.any())
    assert saw_out


@pytest.mark.parametrize("K", [2, 6])
def test_team_map_and_rows_stay_one_map_across_step_kinds(K):
    """The compiled step keeps the team's one known map, the torch operations every robot's row:
    a team that switches between them mid-episode (and resets some teams on the way) gives the
    states, known maps and observation reads of a team that only takes the torch operations."""
    from permqn.world import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba off")
    B = 4
    grids = RandomMaps(12, 12, 0.2).sample(B, torch.Generator().manual_seed(K))
    mixed, plain = (TeamWorld(B, K, 12, 12, device="cpu") for _ in range(2))
    plain.world.fused = plain.fused_resolve = False
    for tw in (mixed, plain):
        _reset(tw, grids, K, team=True)
    gen = torch.Generator().manual_seed(K + 7)
    for t in range(90):
        compiled = (t // 15) % 2 == 0
        mixed.world.fused = mixed.fused_resolve = compiled
        a = torch.randint(0, 4, (B, K), generator=gen)
        mixed.step(a), plain.step(a)
        assert mixed.rows_current is not compiled  # the compiled step leaves the rows behind
        assert torch.equal(mixed.known_map(), plain.known_map()), f"step {t}"
        for tw in (mixed, plain):  # the running count of cells covered by more than one robot
            assert torch.equal(tw.shared_cells(), tw.shared.flatten(1).sum(1)), f"step {t}"
        (c1, o1), (c2, o2) = mixed.codes_flat(), plain.codes_flat()
        cells = torch.randint(0, 144, (B * K, 5), generator=gen)
        assert torch.equal(c1.take(cells + o1[:, None]), c2.take(cells + o2[:, None])), f"step {t}"
        if t == 40:  # new episodes for two teams, in the middle of a compiled phase
            some = torch.tensor([1, 3])
            for tw in (mixed, plain):
                tw.reset(some, grids[some], torch.ones_like(grids[some]), "m", np.random.default_rng(9),
                         torch.Generator().manual_seed(9))
    _same(_team_state(mixed), _team_state(plain), "end")
