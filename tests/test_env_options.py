"""CoverageEnv's options (EnvOptions): the keyword form, validation, and the memory guard."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest
import torch

import permqn
from permqn.common.config import EnvConfig
from permqn.common.errors import InputError
from permqn.common.maps import RandomMaps, estimate_env_bytes
from permqn.envs.coverage import CoverageEnv, EnvOptions, env_options, make_env

MAP = Path(permqn.__file__).parent / "data" / "maps" / "random-32-32-20.map"


def test_options_and_keywords_build_the_same_env():
    a = CoverageEnv(MAP, batch_size=(3,), seed=2, options=EnvOptions(obs_crop=5, dock=True, obs_scales=(1, 3)))
    b = CoverageEnv(MAP, batch_size=(3,), seed=2, obs_crop=5, dock=True, obs_scales=(1, 3))
    c = CoverageEnv(MAP, batch_size=(3,), seed=2, options=EnvOptions(obs_crop=9), obs_crop=5, dock=True,
                    obs_scales=[1, 3])  # keywords replace the options' fields
    assert a.options == b.options and a.channel_names == b.channel_names == c.channel_names
    ta, tb, tc = a.reset(), b.reset(), c.reset()
    for _ in range(5):
        action = torch.tensor([0, 3, 4])
        ta, tb, tc = (e.fast_step(action) for e in (a, b, c))
    assert torch.equal(ta["observation"], tb["observation"]) and torch.equal(ta["observation"], tc["observation"])
    assert a.dock and a.action_spec.n == 5 and a.obs_crop == 5


def test_every_field_is_a_keyword_and_make_env_builds_the_options():
    names = {f.name for f in dataclasses.fields(EnvOptions)}
    assert {"obs_crop", "obs_scales", "obs_global", "dock", "recharge", "charge_steps", "dynamic_obstacles",
            "high_cost_density", "reward", "max_steps", "include_known_map", "memory_limit_gb"} <= names
    cfg = EnvConfig(map=str(MAP), obs_crop=7, recharge=2, memory_limit_gb=3.0, budget_factor=[1.0, 2.0])
    opts = env_options(cfg)
    assert opts.obs_crop == 7 and opts.recharge == 2 and opts.memory_limit_gb == 3.0
    assert opts.budget_factor == (1.0, 2.0)
    env = make_env(cfg, seed=1, batch_size=2, include_known_map=True, start=(0, 0))
    assert env.options.memory_limit_gb == 3.0 and env.include_known_map and env.start == (0, 0)
    assert env.dock and env.return_to_base and env.budget_factor == (1.0, 2.0)


@pytest.mark.parametrize("kwargs,match", [
    (dict(obs_crop=4), "obs_crop: must be an odd number >= 3, got 4"),
    (dict(obs_scales=(1, 0)), "obs_scales: must be a list of positive integers"),
    (dict(obs_scales=3), "obs_scales: must be a list of positive integers, got 3"),
    (dict(state_encoding="grid"), "state_encoding: must be one of position, position_neighbours"),
    (dict(recharge=-1), "recharge: must be an integer >= 0"),
    (dict(charge_steps=0), "charge_steps: must be an integer >= 1"),
    (dict(recharge_fraction=1.5), "recharge_fraction: must be in"),
    (dict(high_cost_density=2.0), "high_cost_density: must be in"),
    (dict(high_cost=0), "high_cost: must be a number > 0"),
    (dict(dynamic_obstacles=-1), "dynamic_obstacles: must be an integer >= 0"),
    (dict(max_steps=0), "max_steps: must be None or an integer >= 1"),
    (dict(budget_factor=(2.0, 1.0)), "budget_factor: must be a number > 0 or a"),
    (dict(budget_factor=0), "budget_factor: must be a number > 0"),
    (dict(home_spare_steps=0), "home_spare_steps: must be a number > 0"),
    (dict(memory_limit_gb=-1), "memory_limit_gb: must be None or a number > 0"),
    (dict(obs_home_closer=True), "obs_home_closer: needs obs_home_guide"),
    (dict(obs_crp=3), "obs_crp: not an option of CoverageEnv; did you mean obs_crop"),
    (dict(sensor_range=0), "sensor_range: must be >= 1"),
    (dict(batch_size=(2, 2)), r"batch_size: must be \(\) or \(B,\)"),
    (dict(options={"obs_crop": 3}), "options: must be an EnvOptions"),
])
def test_bad_options_are_one_line_input_errors(kwargs, match):
    with pytest.raises(InputError, match=match) as err:
        CoverageEnv(MAP, **kwargs)
    assert "\n" not in str(err.value)


def test_a_world_too_large_for_memory_stops_before_allocating():
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"RandomMaps.*needs about 298\.0 GiB for a 100000x100000 map x 1 envs"):
        CoverageEnv(RandomMaps(100000, 100000, 0.2), batch_size=(1,))
    with pytest.raises(InputError, match="needs about"):
        CoverageEnv(torch.zeros(1, 1, dtype=torch.bool).expand(100000, 100000), batch_size=(1,),
                    memory_limit_gb=1.0)  # an array source (a view: nothing allocated)
    assert time.perf_counter() - t0 < 5
    # the limit given flows through: a batch of small maps above a tiny limit, and below a large one
    need = estimate_env_bytes(32, 32, 8)
    with pytest.raises(InputError, match=f"{MAP}: needs about"):
        CoverageEnv(MAP, batch_size=(8,), memory_limit_gb=need / 2**30 / 2)
    CoverageEnv(MAP, batch_size=(8,), memory_limit_gb=need / 2**30 * 2)
    with pytest.raises(InputError, match="env.random_height: needs about"):
        make_env(EnvConfig(memory_limit_gb=1e-6), batch_size=4)
