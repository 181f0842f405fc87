"""The fused CPU kernels (permqn.world.kernels) against the torch path, step by step.

Two envs with the same seed, one stepping through the kernels and one through the torch ops, get
the same random actions; after every step every state tensor of the world, every event, every
observation byte and every other output must be equal.
"""

import numpy as np
import pytest
import torch

from permqn.common.config import RewardConfig
from permqn.envs.coverage import REWARD_PART_KEYS, CoverageEnv
from permqn.paper.rewards import reward_terms
from permqn.common.maps import RandomMaps, load_map
from permqn.world import kernels
from permqn.world.core import World

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed (or PERMQN_FUSED=0)")


REWARD_KEYS = set(REWARD_PART_KEYS) | {"reward"}


def _torch_path(env: CoverageEnv) -> CoverageEnv:
    kernels.set_enabled(env, False)
    assert not (env.world.fused or env.views.fused or env.guide.fused or env.fused_reward)
    return env


def _pair(source, batch, **kwargs):
    a = CoverageEnv(source, batch_size=[batch], seed=3, **kwargs)
    b = _torch_path(CoverageEnv(source, batch_size=[batch], seed=3, **kwargs))
    assert a.world.fused and a.views.fused and a.guide.fused
    return a, b


def _state(world: World) -> dict:
    return {k: v for k, v in vars(world).items() if isinstance(v, torch.Tensor)}


def _compare(a: CoverageEnv, b: CoverageEnv, tda, tdb) -> None:
    sa, sb = _state(a.world), _state(b.world)
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key
    for buf in ("src", "counts", "kpad"):
        assert torch.equal(getattr(a.views, buf), getattr(b.views, buf)), buf
    assert set(tda.keys(True, True)) == set(tdb.keys(True, True))
    for key in tda.keys(True, True):
        if key in REWARD_KEYS or (isinstance(key, tuple) and key[-1] in REWARD_KEYS):
            # kernels.reward_terms computes in float64, the torch function in float32
            torch.testing.assert_close(tda[key], tdb[key], rtol=1e-5, atol=2e-6, msg=str(key))
        else:
            assert torch.equal(tda[key], tdb[key]), key


MAPS = {
    "random": lambda batch: RandomMaps(13, 17, 0.25).sample(batch, torch.Generator().manual_seed(5)).numpy(),
    # small maps: episodes end (success, the 90 % / 99 % marks, an empty battery) and auto-reset
    "tiny": lambda batch: RandomMaps((2, 4), (3, 5), (0.0, 0.3)),
    "generated": lambda batch: RandomMaps((8, 20), (9, 16), (0.1, 0.3)),
    "lak307d": lambda batch: load_map("permqn/data/maps/lak307d.map"),
}


FUSED_OPTIONS = [
    dict(),
    dict(sensor_range=3, obs_guide=True),
    dict(obs_scales=(1, 3), obs_global=False, high_cost_density=0.3, state_encoding="position_neighbours"),
    dict(return_to_base=True, obs_home=True, obs_crop=7),
    dict(obs_crop=19, obs_scales=(1, 5)),  # crop rows longer than the kernel's two 8-byte moves
]
#: The fast tier steps each option set on one map and batch; the slow tier runs every combination.
FUSED_FAST = {(0, "tiny", 3), (1, "random", 3), (2, "generated", 3), (3, "random", 1), (4, "random", 3)}


@pytest.mark.parametrize("options,maps,batch", [
    pytest.param(options, maps, batch, id=f"options{i}-{maps}-{batch}",
                 marks=() if (i, maps, batch) in FUSED_FAST else pytest.mark.slow)
    for i, options in enumerate(FUSED_OPTIONS) for maps in MAPS for batch in (1, 3, 64)
])
def test_fused_step_is_the_torch_step(batch, maps, options):
    source = MAPS[maps](batch)
    if maps == "random" and batch == 1:
        source = source[0]
    if maps == "tiny":
        options = dict(options, budget_factor=6.0)
    a, b = _pair(source, batch, **options)
    tda, tdb = a.reset(), b.reset()
    _compare(a, b, tda, tdb)
    gen = torch.Generator().manual_seed(7)
    steps = 120 if batch < 64 else 40
    ends, marks = 0, False
    for _ in range(steps):
        action = torch.randint(0, 4, (batch,), generator=gen)
        # the world's events, field by field, then a whole env step on the same state
        ev_a, ev_b = a.world.step(action.clone()), b.world.step(action.clone())
        for field in ("moved", "bump", "new_cell", "revisit", "cost", "p_prev", "touched", "touched_old",
                      "touched_first"):
            assert torch.equal(getattr(ev_a, field), getattr(ev_b, field)), field
        a.views.update(None, ev_a.touched, ev_a.touched_old, ev_a.touched_first)
        b.views.update(None, ev_b.touched, ev_b.touched_old, ev_b.touched_first)
        tda = a.step(tda.set("action", action.clone()))
        tdb = b.step(tdb.set("action", action.clone()))
        _compare(a, b, tda, tdb)
        marks |= bool((a.world.t90 >= 0).any())
        tda, tdb = tda["next"], tdb["next"]
        # episodes that end start again (the auto-reset of a collector)
        if bool(tda["done"].any()):
            ends += int(tda["done"].sum())
            mask = tda["done"].reshape(batch)
            tda = a.reset(tda.clone().set("_reset", mask.clone()))
            tdb = b.reset(tdb.clone().set("_reset", mask.clone()))
            _compare(a, b, tda, tdb)
    if maps == "tiny":
        assert ends > 0 and marks


def test_fused_kernels_are_off_where_they_do_not_apply():
    grid = np.zeros((6, 6), dtype=bool)
    assert not CoverageEnv(grid, batch_size=[1], dock=True, return_to_base=True).world.fused
    assert not CoverageEnv(grid, batch_size=[1], dynamic_obstacles=1).world.fused
    assert CoverageEnv(grid, batch_size=[1]).world.fused


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("density,start", [((0.1, 0.4), None), ((0.9, 0.999), None), ((0.0, 0.3), (1, 2))])
def test_reset_labelled_while_drawn_is_the_scipy_reset(threads, density, start, monkeypatch):
    """Generated maps labelled chunk by chunk in threads as they are drawn (ChunkLabeller) give the
    bases and coverable masks of the scipy labelling, all-obstacle maps (a fallback cell) included."""
    import permqn.common.maps as maps_lib

    monkeypatch.setattr(maps_lib, "SAMPLE_CHUNK_CELLS", 3 * 12 * 14)  # several chunks
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        worlds = []
        for on in (True, False):
            monkeypatch.setattr(kernels, "AVAILABLE", on)
            env = CoverageEnv(RandomMaps((6, 12), (5, 14), density), batch_size=[50], seed=4, start=start)
            try:
                env.reset()
            except Exception as e:  # a start on an obstacle: the same one-line error either way
                worlds.append(str(e))
                continue
            worlds.append(env.world)
    finally:
        torch.set_num_threads(previous)
    if isinstance(worlds[0], str) or isinstance(worlds[1], str):
        assert worlds[0] == worlds[1] and "start (1, 2) is on an obstacle" in worlds[0]
        return
    for key in ("obstacle", "coverable", "base", "pos", "n_free", "known", "codes"):
        assert torch.equal(getattr(worlds[0], key), getattr(worlds[1], key)), key
    assert (worlds[0].n_free == 1).any() or density[0] < 0.5


@pytest.mark.parametrize("threads", [1, 2])
def test_chunk_labeller_with_a_start_is_the_scipy_labelling(threads, monkeypatch):
    from permqn.world.components import ChunkLabeller, ComponentCache

    grids = RandomMaps(9, 11, 0.35).sample(40, torch.Generator().manual_seed(8))
    start = (4, 5)
    grids[:, start[0], start[1]] = False
    labeller = ChunkLabeller(40, 9, 11, start, threads)
    for i in range(0, 40, 7):  # the chunks sample_with_inside would hand over
        labeller(i, min(40, i + 7), grids[i:i + 7])
    bases, cover, n_free = ComponentCache().bases_and_coverable(grids, start, None, "test", labelled=labeller)
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    ref_bases, ref_cover, ref_n = ComponentCache().bases_and_coverable(grids, start, None, "test")
    assert torch.equal(bases, ref_bases) and torch.equal(cover, ref_cover) and torch.equal(n_free, ref_n)
    assert (n_free < (~grids).flatten(1).sum(1)).any()  # some start lies in a smaller component


@pytest.mark.parametrize("batch,window,limit", [(1, 10, 2), (7, 5, 1), (64, 10, 3)])
def test_fused_stagnation_update_is_the_torch_one(batch, window, limit, monkeypatch):
    from permqn.paper.memory import StagnationDetector

    g = torch.Generator().manual_seed(batch)
    a, b = StagnationDetector(batch, window, limit), StagnationDetector(batch, window, limit)
    fired = 0
    for t in range(200):
        new_cell = torch.rand(batch, generator=g) < 0.3
        key = torch.randint(-1, 6, (batch,), generator=g)
        monkeypatch.setattr(kernels, "AVAILABLE", True)
        out_a = a.update(new_cell, key)
        monkeypatch.setattr(kernels, "AVAILABLE", False)
        out_b = b.update(new_cell, key)
        assert torch.equal(out_a, out_b) and torch.equal(a.keys, b.keys) and torch.equal(a.since_new, b.since_new)
        assert a.pointer == b.pointer
        fired += int(out_a.sum())
        if t % 37 == 0:
            mask = torch.rand(batch, generator=g) < 0.5
            a.reset(mask)
            b.reset(mask)
    assert fired > 0


@pytest.mark.parametrize("shape", [(1, 7), (3, 4), (9, 9), (33, 41)])
def test_fused_search_is_the_wavefront(shape):
    """The guide's compiled breadth-first search gives nearest_target_moves' moves and distances."""
    from permqn.world.search import nearest_target_moves
    from permqn.world.cells import FREE, VISITED
    from test_planning import _random_known

    H, W = shape
    codes, pos = _random_known(64, H, W, seed=H * W + 1)
    visited = codes == VISITED
    known = torch.where(visited, torch.tensor(FREE, dtype=torch.int8), codes).contiguous()
    moves, dist = nearest_target_moves(known, pos, visited)
    got_moves, got_dist = kernels.nearest_moves(known, visited, pos)
    assert torch.equal(got_moves, moves) and torch.equal(got_dist, dist)
    assert (dist > 2).any() or H * W < 20


@pytest.mark.parametrize("options", [
    dict(), dict(coverage_modulation="periodic"), dict(path_length_mode="cumulative"), dict(energy_mode="delta"),
    dict(energy_aware=False, constant_weights=[0.9, 0.2, 0.3]),
    dict(guide_shaping=0.3, coverage_bonus=2.0, return_bonus=1.0, empty_battery_penalty=3.0, bump_penalty=0.7),
])
def test_fused_reward_terms_are_the_equations(options):
    """fused.reward_terms against permqn.paper.rewards.reward_terms (Eqs 2-10) on random inputs, the
    battery threshold n and its float32 neighbour below it, empty and full batteries included."""
    cfg = RewardConfig(**options)
    g = torch.Generator().manual_seed(0)
    B = 2000
    new_cell = torch.rand(B, generator=g) < 0.5
    revisit = ~new_cell & (torch.rand(B, generator=g) < 0.5)
    bump = torch.rand(B, generator=g) < 0.2
    steps, path = torch.randint(0, 70000, (B,), generator=g), torch.randint(0, 70000, (B,), generator=g)
    p = torch.rand(B, generator=g)
    p[:10], p[20:30], p[30:40] = cfg.n, 0.0, 1.0
    p[10:20] = torch.nextafter(torch.tensor(cfg.n), torch.tensor(0.0))
    p_prev = (p + 0.01 * torch.rand(B, generator=g)).clamp(max=1)
    full, at_base = torch.rand(B, generator=g) < 0.1, torch.rand(B, generator=g) < 0.3
    gd_prev, gd = torch.randint(0, 50, (B,), generator=g), torch.randint(0, 50, (B,), generator=g)
    ref = reward_terms(cfg, new_cell=new_cell, revisit=revisit, bump=bump, step_count=steps.float(),
                       path_length=path, p_battery=p, p_battery_prev=p_prev, full_coverage=full, at_base=at_base,
                       battery_empty=p == 0, guide_dist_prev=gd_prev, guide_dist=gd)
    out = kernels.reward_terms(cfg, kernels.reward_constants(cfg), new_cell=new_cell, revisit=revisit, bump=bump,
                             steps=steps, path=path, p=p, p_prev=p_prev, full=full, at_base=at_base, empty=p == 0,
                             guide_dist_prev=gd_prev, guide_dist=gd)
    for k, key in enumerate(list(REWARD_PART_KEYS) + ["reward"]):
        torch.testing.assert_close(out[k], ref[key], rtol=1e-5, atol=2e-6, msg=key)
    # the branch of Eq 4 at p = n exactly (the first, as printed) and just below it
    assert torch.equal(out[1][:10] > out[1][10:20], ref["r_energy"][:10] > ref["r_energy"][10:20])


def test_s1_key_expansion_is_the_key_tables():
    """The observation kernel expands 8 key bytes at once with bit operations; they must give the
    builder's key tables (free, obstacle, visited, frontier) for every key."""
    env = CoverageEnv(RandomMaps(8, 8, 0.2), batch_size=[1], seed=0)
    keys = np.arange(8, dtype=np.uint64)
    word = np.uint64(sum(int(k) << (8 * i) for i, k in enumerate(keys)))
    planes = kernels._expand_key8(word)
    for p, plane in zip((0, 1, 2, 3), planes):  # the kernel's return order: free, obstacle, visited, frontier
        got = [(int(plane) >> (8 * i)) & 0xFF for i in range(8)]
        assert got == env.views._key_planes[p].tolist(), p
