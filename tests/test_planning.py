"""Tests for permqn.world.search (the batched wavefront, windowed and whole-grid) and the component labelling."""

import numpy as np
import pytest
import torch

from permqn.common import maps as maps_lib
from permqn.world.search import nearest_target_moves, passable_and_target, wavefront_moves
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED
from permqn.world.components import ComponentCache


def _random_known(B, H, W, seed):
    g = torch.Generator().manual_seed(seed)
    # Mostly visited, some obstacles, a few targets (unknown / free): targets at every distance.
    u = torch.rand(B, H, W, generator=g)
    codes = torch.full((B, H, W), VISITED, dtype=torch.int8)
    codes[u < 0.25] = OBSTACLE
    codes[u > 0.995] = UNKNOWN
    codes[(u > 0.99) & (u <= 0.995)] = FREE
    pos = torch.stack([torch.randint(0, H, (B,), generator=g), torch.randint(0, W, (B,), generator=g)], 1)
    codes[torch.arange(B), pos[:, 0], pos[:, 1]] = VISITED
    return codes, pos


@pytest.mark.parametrize("B", [1, 7, 64])
@pytest.mark.parametrize("radii", [(), (2,), (4, 12), (1, 3, 30)])
def test_windowed_wavefront_equals_whole_grid(B, radii):
    codes, pos = _random_known(B, 33, 41, seed=B)
    if B > 1:  # robot 0 gets a target next to it
        r, c = pos[0].tolist()
        codes[0, r - 1 if r > 0 else r + 1, c] = UNKNOWN
    passable, target = passable_and_target(codes)
    ref_moves, ref_dist = wavefront_moves(passable, target, pos)
    moves, dist = nearest_target_moves(codes, pos, radii=radii)
    assert torch.equal(moves, ref_moves) and torch.equal(dist, ref_dist)
    assert (ref_dist > 12).any()  # targets beyond the windows: the whole-grid fallback runs
    assert B == 1 or (ref_dist == 1).any()


def test_wavefront_hand_values():
    # 1 x 5 corridor: robot at 0, target at 4 behind known-free cells: 4 moves, first move right.
    codes = torch.tensor([[[VISITED, VISITED, VISITED, VISITED, UNKNOWN]]], dtype=torch.int8)
    moves, dist = nearest_target_moves(codes, torch.tensor([[0, 0]]))
    assert moves.tolist() == [[False, False, False, True]] and dist.tolist() == [4]
    codes[0, 0, 2] = OBSTACLE  # the only way is blocked: nothing reachable
    moves, dist = nearest_target_moves(codes, torch.tensor([[0, 0]]))
    assert not moves.any() and dist.tolist() == [0]


@pytest.mark.parametrize("path", ["scipy", "cached", "fused"])
@pytest.mark.parametrize("density", [0.3, 0.55])
def test_batched_bases_and_coverable_match_the_single_map_functions(path, density, monkeypatch):
    from permqn.world import kernels

    if path == "fused" and not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(kernels, "AVAILABLE", path == "fused")
    cache = path == "cached"
    # dense maps have many components of equal size: the tie goes to the first in row-major order
    grids = maps_lib.RandomMaps(20, 24, density).sample(40, torch.Generator().manual_seed(3))
    grids[0] = True  # two free blocks of equal size, the second one's first cell earlier in row 10
    grids[0, 10:15, 2:7] = False
    grids[0, 2:7, 14:19] = False
    if cache:
        grids = torch.cat([grids, grids[:2]])  # repeated maps come from the cache
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    bases, cover, n_free = ComponentCache().bases_and_coverable(grids, None, rng_a, "test", cache=cache)
    for j, g in enumerate(grids.numpy()):
        base = maps_lib.pick_start(g, rng_b)
        assert tuple(bases[j].tolist()) == base
        assert np.array_equal(cover[j].numpy(), maps_lib.coverable_mask(g, base))
        assert n_free[j] == cover[j].sum()
    start = tuple(int(x) for x in bases[1])
    ok = ~grids[:, start[0], start[1]]
    bases, cover, _ = ComponentCache().bases_and_coverable(grids[ok], start, rng_a, "test", cache=cache)
    for j, g in enumerate(grids[ok].numpy()):
        assert tuple(bases[j].tolist()) == start
        assert np.array_equal(cover[j].numpy(), maps_lib.coverable_mask(g, start))


@pytest.mark.parametrize("shape", [(3, 4), (9, 9), (33, 41)])
def test_python_first_moves_equal_the_batched_wavefront(shape):
    from permqn.world.search import first_moves

    H, W = shape
    codes, pos = _random_known(32, H, W, seed=H * W)
    moves, dist = nearest_target_moves(codes, pos)
    for b in range(32):
        flat = codes[b].numpy().tobytes()
        start = int(pos[b, 0]) * W + int(pos[b, 1])
        got = first_moves(flat, H, W, start, max_cells=10**9)
        assert got == (sum(1 << a for a in range(4) if moves[b, a]), int(dist[b]))
        if got[1] > 2:  # past max_cells the search gives up (the caller falls back to the wavefront)
            assert first_moves(flat, H, W, start, max_cells=1) is None
    assert (dist == 0).any() or (dist > 2).any()


@pytest.mark.parametrize("batch", [1, 3, 8])
def test_guide_small_batch_path_equals_the_wavefront(batch):
    """The env's guide gives the same moves and distances with and without the Python search
    (batch 8 is above World.PYTHON_MAX_BATCH: the wavefront either way), far targets included."""
    from permqn.envs.coverage import CoverageEnv

    env = CoverageEnv(maps_lib.RandomMaps(30, 30, 0.2), batch_size=[batch], seed=3, obs_guide=True)
    env.reset()
    gen = torch.Generator().manual_seed(1)
    for step in range(120):
        got = env.guide()
        want = nearest_target_moves(env.world.known, env.world.pos, env.world.visited)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        env.fast_step(torch.randint(0, 4, (batch,), generator=gen))
