"""The fused CPU kernels (permqn.world.fused) against the torch path, step by step.

Two envs with the same seed, one stepping through the kernels and one through the torch ops, get
the same random actions; after every step every state tensor of the world, every event, every
observation byte and every other output must be equal.
"""

import numpy as np
import pytest
import torch

from permqn.envs import CoverageEnv
from permqn.maps import RandomMaps, load_map
from permqn.world import fused
from permqn.world.core import World

pytestmark = pytest.mark.skipif(not fused.AVAILABLE, reason="numba is not installed (or PERMQN_FUSED=0)")


def _torch_path(env: CoverageEnv) -> CoverageEnv:
    env.world.fused = False
    env.views._fused = False
    env.guide.fused = False
    return env


def _pair(source, batch, **kwargs):
    a = CoverageEnv(source, batch_size=[batch], seed=3, **kwargs)
    b = _torch_path(CoverageEnv(source, batch_size=[batch], seed=3, **kwargs))
    assert a.world.fused and a.views._fused and a.guide.fused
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
        assert torch.equal(tda[key], tdb[key]), key


MAPS = {
    "random": lambda batch: RandomMaps(13, 17, 0.25).sample(batch, torch.Generator().manual_seed(5)).numpy(),
    "generated": lambda batch: RandomMaps((8, 20), (9, 16), (0.1, 0.3)),
    "lak307d": lambda batch: load_map("permqn/data/maps/lak307d.map"),
}


@pytest.mark.parametrize("batch", [1, 3, 64])
@pytest.mark.parametrize("maps", list(MAPS))
@pytest.mark.parametrize("options", [
    dict(),
    dict(sensor_range=3, obs_guide=True),
    dict(obs_scales=(1, 3), obs_global=False, high_cost_density=0.3),
    dict(return_to_base=True, obs_home=True, obs_crop=7),
])
def test_fused_step_is_the_torch_step(batch, maps, options):
    source = MAPS[maps](batch)
    if maps == "random" and batch == 1:
        source = source[0]
    a, b = _pair(source, batch, **options)
    tda, tdb = a.reset(), b.reset()
    _compare(a, b, tda, tdb)
    gen = torch.Generator().manual_seed(7)
    steps = 120 if batch < 64 else 40
    for _ in range(steps):
        action = torch.randint(0, 4, (batch,), generator=gen)
        tda = a.step(tda.set("action", action.clone()))
        tdb = b.step(tdb.set("action", action.clone()))
        _compare(a, b, tda, tdb)
        tda, tdb = tda["next"], tdb["next"]
        # episodes that end start again (the auto-reset of a collector)
        if bool(tda["done"].any()):
            tda = a.reset(tda.clone())
            tdb = b.reset(tdb.clone())
            _compare(a, b, tda, tdb)


def test_fused_kernels_are_off_where_they_do_not_apply():
    grid = np.zeros((6, 6), dtype=bool)
    assert not CoverageEnv(grid, batch_size=[1], dock=True, return_to_base=True).world.fused
    assert not CoverageEnv(grid, batch_size=[1], dynamic_obstacles=1).world.fused
    assert CoverageEnv(grid, batch_size=[1]).world.fused
