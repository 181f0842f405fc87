"""The Gymnasium entry point (permqn.envs.gym): check_env, seeding, and the vector form."""

from pathlib import Path

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium", reason="Gymnasium is not installed (pip install 'permqn[gym]')")

import permqn.envs.gym  # noqa: E402,F401  (registers the env)
from permqn.envs.coverage import CoverageEnv  # noqa: E402

MAP = Path(__file__).resolve().parents[1] / "permqn/data/maps/random-32-32-20.map"
SMALL = dict(obs_crop=5, obs_scales=(1, 3))


@pytest.mark.parametrize("source", [None, MAP])
def test_check_env(source):
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("permqn/Coverage-v0", map_source=source, **SMALL)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and 0.0 < info["coverage"] <= 1.0


def test_same_rules_and_observation_as_the_torchrl_env():
    """A Gymnasium episode equals the torchrl env's, step for step, with the same seed."""
    import torch
    from tensordict import TensorDict

    genv = gymnasium.make("permqn/Coverage-v0", map_source=MAP, budget_factor=0.2, **SMALL).unwrapped
    tenv = CoverageEnv(MAP, seed=5, budget_factor=0.2, **SMALL)
    obs, info = genv.reset(seed=5)
    td = tenv.reset()
    np.testing.assert_array_equal(obs, td["observation"].numpy())
    rng = np.random.default_rng(0)
    for t in range(400):
        a = int(rng.integers(4))
        obs, r, term, trunc, info = genv.step(a)
        nxt = tenv.step(TensorDict({"action": torch.tensor(a)}, batch_size=[]))["next"]
        np.testing.assert_array_equal(obs, nxt["observation"].numpy())
        assert r == pytest.approx(float(nxt["reward"])) and term == bool(nxt["terminated"])
        assert info["position"].tolist() == nxt["position"].tolist()
        if term or trunc:
            break
    assert term or trunc  # budget 0.2 x n_free: the episode ends within the loop


@pytest.mark.parametrize("num_envs", [1, 4])
def test_vector_env(num_envs):
    env = gymnasium.make_vec("permqn/Coverage-v0", num_envs=num_envs, vectorization_mode="vector_entry_point",
                             map_source=MAP, budget_factor=0.05, **SMALL)
    obs, info = env.reset(seed=1)
    assert obs.shape == (num_envs, *env.single_observation_space.shape) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    ended = 0
    done = np.zeros(num_envs, dtype=bool)
    for _ in range(120):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert obs.shape[0] == rew.shape[0] == term.shape[0] == num_envs
        # a robot that finished on the previous step has made the first step of its next episode
        assert (info["step_count"][done] == 1).all()
        done = term | trunc
        if done.any():
            ended += int(done.sum())
            assert info["_final_obs"].tolist() == done.tolist()
            for i in np.flatnonzero(done):
                assert env.single_observation_space.contains(info["final_obs"][i])
    assert ended >= num_envs  # budget 0.05 x n_free: every robot finishes at least one episode
    env.close()


def test_a_world_too_large_for_memory_is_a_one_line_error_before_allocating():
    import time

    from permqn.common.errors import InputError
    from permqn.common.maps import RandomMaps

    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"needs about .* GiB for a 100000x100000 map"):
        gymnasium.make("permqn/Coverage-v0", map_source=RandomMaps(100000, 100000, 0.2))
    with pytest.raises(InputError, match="above the limit of 0.0 GiB"):
        gymnasium.make_vec("permqn/Coverage-v0", num_envs=4, vectorization_mode="vector_entry_point",
                           map_source=MAP, memory_limit_gb=1e-6)
    assert time.perf_counter() - t0 < 5


def test_an_unknown_option_names_the_closest():
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match="obs_crp: not an option of CoverageEnv; did you mean obs_crop"):
        gymnasium.make("permqn/Coverage-v0", map_source=MAP, obs_crp=5)
