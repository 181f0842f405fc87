"""The team env (permqn.envs.team) under torchrl's checks, K = 1 against the single-robot env, and
the PettingZoo parallel env (permqn.pettingzoo)."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from permqn.common.errors import InputError
from permqn.common.maps import RandomMaps
from permqn.envs.coverage import CoverageEnv
from permqn.envs.team import TeamEnv

MAP = "permqn/data/maps/random-32-32-20.map"


@pytest.mark.parametrize("K,B,kw", [(1, 1, {}), (2, 3, {}), (4, 2, dict(comm_range=3)),
                                    (3, 1, dict(return_to_base=True, dock=True, include_known_map=True))])
def test_check_env_specs(K, B, kw):
    env = TeamEnv(MAP, robots=K, batch_size=(B,), seed=1, **kw)
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)
    assert td["next", "agents", "reward"].shape == (B, 30, K, 1)
    assert td["next", "done"].shape == (B, 30, 1)
    assert td["agents", "observation"].shape == (B, 30, K, 2, 11, 11)


def test_random_maps_and_partial_reset():
    env = TeamEnv(RandomMaps(12, 12, 0.2), robots=3, batch_size=(2,), seed=0)
    env.reset()
    td = env.fast_step(torch.zeros(2, 3, dtype=torch.long))
    td["_reset"] = torch.tensor([[True], [False]])
    td2 = env.reset(td)
    assert env.team.team_steps.tolist() == [0, 1]
    assert td2["team_step_count"][:, 0].tolist() == [0, 1]


def test_one_robot_follows_the_single_robot_env():
    """K = 1: the same bases, positions, coverage and episode ends as a CoverageEnv (same seed)."""
    single = CoverageEnv(MAP, batch_size=(3,), seed=4, obs_crop=3, obs_scales=(1,), obs_global=False)
    team = TeamEnv(MAP, robots=1, batch_size=(3,), seed=4)
    a, b = single.reset(), team.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(200):
        assert torch.equal(a["position"], b["agents", "position"][:, 0])
        assert torch.equal(a["coverage"], b["coverage"])
        act = torch.randint(0, 4, (3,), generator=gen)
        a = single.fast_step(act)
        b = team.fast_step(act.view(3, 1))
        assert torch.equal(a["done"], b["done"]) and torch.equal(a["step_count"], b["agents", "step_count"][:, 0])
        assert torch.equal(a["new_cell"].float(), b["agents", "reward"][:, 0])
        if bool(a["done"].all()):
            break


def test_observation_and_mask_see_the_mates():
    env = TeamEnv(torch.zeros(5, 5, dtype=torch.bool), robots=3, start=(2, 2), obs_crop=3)
    td = env.reset()
    assert td["agents", "position"][0].tolist() == [[2, 2], [1, 2], [3, 2]]
    mates = td["agents", "observation"][0, 0, 1]
    assert mates.tolist() == [[0, 255, 0], [0, 0, 0], [0, 255, 0]]
    mask = td["agents", "action_mask"][0]
    assert mask[0].tolist() == [False, False, True, True]  # robot 0: up and down hold mates
    assert mask[1].tolist() == [True, False, True, True]
    assert (td["agents", "team_position"][0] == td["agents", "position"][0]).all()


def test_bad_inputs():
    with pytest.raises(InputError, match="robots"):
        TeamEnv(MAP, robots=0)
    with pytest.raises(InputError, match="robots"):
        TeamEnv(MAP, robots=65)
    tiny = torch.ones(3, 3, dtype=torch.bool)
    tiny[1, 1] = tiny[1, 2] = False
    with pytest.raises(InputError, match="robots"):
        TeamEnv(tiny, robots=3, start=(1, 1))
    with pytest.raises(InputError, match="robots"):
        TeamEnv(tiny, robots=3).reset()


def test_pettingzoo_parallel_api():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from permqn.pettingzoo import TeamParallelEnv

    env = TeamParallelEnv(RandomMaps(10, 10, 0.2), robots=3, seed=0)
    parallel_api_test(env, num_cycles=400)
    obs, infos = env.reset(seed=3)
    assert set(obs) == {"robot_0", "robot_1", "robot_2"}
    assert obs["robot_0"]["observation"].shape == (2, 11, 11)
