"""Gymnasium entry point: the coverage world for Stable-Baselines3, CleanRL, RLlib and friends.

Importing this module registers ``permqn/Coverage-v0``::

    import gymnasium as gym
    import permqn.gym  # noqa: F401  (registers the env)

    env = gym.make("permqn/Coverage-v0", map_source="permqn/data/maps/random-32-32-20.map")
    vec = gym.make_vec("permqn/Coverage-v0", num_envs=16, vectorization_mode="vector_entry_point")

* :class:`CoverageGymEnv` -- one robot: a :class:`gymnasium.Env` over an unbatched
  :class:`permqn.envs.coverage.CoverageEnv`. Observation: the env's ``"observation"`` (uint8
  ``[C, L, L]``, the network input of ``docs/research/neural.md``); action: ``Discrete(4)`` (up, down,
  left, right); reward, ``terminated`` and ``truncated`` as the torchrl env's; ``info`` holds the
  scalar state keys (coverage, battery, position, ...).
* :class:`CoverageVectorEnv` -- ``num_envs`` robots stepped together by one batched
  :class:`~permqn.envs.coverage.CoverageEnv` (one set of tensor ops per step, not ``num_envs`` Python envs),
  a :class:`gymnasium.vector.VectorEnv` with same-step autoreset: a finished robot's observation is
  already its next episode's first one, its last one is ``info["final_obs"][i]`` (mask
  ``info["_final_obs"]``), as Gymnasium's ``SAME_STEP`` mode specifies.

Both wrap :class:`~permqn.envs.coverage.CoverageEnv` through its public torchrl interface only (``reset`` /
``step`` TensorDicts, specs, ``n_channels``, ``obs_crop``), with the same rules and observation.
Keyword arguments are :class:`~permqn.envs.coverage.CoverageEnv`'s (its basics, ``options=`` an
:class:`~permqn.envs.coverage.EnvOptions`, or that dataclass's fields by name: an unknown name is a
one-line InputError naming the closest); ``map_source`` defaults to the config's default generator
(``RandomMaps(16, 16, 0.2)``: a fresh map per episode). The env's constructor estimates the world's
memory before allocating it (``memory_limit_gb``; default half the machine's memory), so a map too
large is an InputError from ``gymnasium.make`` itself.
Gymnasium is the optional extra ``permqn[gym]``.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
import torch
from tensordict import TensorDict

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError("permqn.envs.gym needs Gymnasium: pip install 'permqn[gym]' (or pip install gymnasium)") from err

from permqn.envs.coverage import CoverageEnv
from permqn.common.maps import RandomMaps

ENV_ID = "permqn/Coverage-v0"

__all__ = ["ENV_ID", "CoverageGymEnv", "CoverageVectorEnv", "register"]

#: Scalar keys of every step copied into ``info`` (``position`` and ``base`` as ``(row, col)``).
INFO_KEYS = ("coverage", "battery", "energy_used", "step_count", "path_length", "n_visited", "n_free",
             "bumps", "revisits", "at_base", "new_cell", "bump")
INFO_VECTOR_KEYS = ("position", "base")


def _source(map_source: Any) -> Any:
    return RandomMaps(16, 16, 0.2) if map_source is None else map_source


def _info(td, batched: bool) -> dict:
    info = {}
    for key in INFO_KEYS:
        value = td.get(key).cpu()
        value = value.reshape(-1) if batched else value.reshape(())
        info[key] = value.numpy() if batched else value.item()
    for key in INFO_VECTOR_KEYS:
        info[key] = td.get(key).cpu().numpy()
    return info


def _observation_space(env: CoverageEnv) -> spaces.Box:
    return spaces.Box(0, 255, shape=(env.n_channels, env.obs_crop, env.obs_crop), dtype=np.uint8)


class CoverageGymEnv(gymnasium.Env):
    """One robot of the coverage world as a Gymnasium env (see the module docstring).

    Args:
        map_source: a map file, a bool ``[H, W]`` array or a :class:`~permqn.common.maps.RandomMaps`
            (default ``RandomMaps(16, 16, 0.2)``).
        seed: the world's seed until ``reset(seed=...)`` gives another.
        **env_kwargs: further :class:`~permqn.envs.coverage.CoverageEnv` arguments (``return_to_base``,
            ``options``, or :class:`~permqn.envs.coverage.EnvOptions` fields: ``budget_factor``,
            ``obs_crop``, ``memory_limit_gb``, ...).
    """

    metadata = {"render_modes": []}

    def __init__(self, map_source: Any = None, *, seed: Optional[int] = None, **env_kwargs):
        env_kwargs.pop("batch_size", None)
        self.env = CoverageEnv(_source(map_source), batch_size=(), seed=seed, **env_kwargs)
        self.observation_space = _observation_space(self.env)
        self.action_space = spaces.Discrete(4)

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
        td = self.env.reset()
        return td["observation"].cpu().numpy(), _info(td, batched=False)

    def step(self, action):
        td = TensorDict({"action": torch.as_tensor(int(action), device=self.env.device)}, batch_size=[],
                        device=self.env.device)
        nxt = self.env.step(td)["next"]
        return (nxt["observation"].cpu().numpy(), float(nxt["reward"].reshape(())),
                bool(nxt["terminated"].reshape(())), bool(nxt["truncated"].reshape(())), _info(nxt, batched=False))


class CoverageVectorEnv(VectorEnv):
    """``num_envs`` robots of one batched :class:`~permqn.envs.coverage.CoverageEnv` as a Gymnasium
    :class:`~gymnasium.vector.VectorEnv` (same-step autoreset; see the module docstring).

    Args:
        num_envs: robots stepped together.
        map_source: as :class:`CoverageGymEnv` (a ``[num_envs, H, W]`` array gives each its map).
        seed: the world's seed until ``reset(seed=...)`` gives another.
        **env_kwargs: further :class:`~permqn.envs.coverage.CoverageEnv` options.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, map_source: Any = None, *, seed: Optional[int] = None, **env_kwargs):
        env_kwargs.pop("batch_size", None)
        self.num_envs = int(num_envs)
        self.env = CoverageEnv(_source(map_source), batch_size=(self.num_envs,), seed=seed, **env_kwargs)
        self.single_observation_space = _observation_space(self.env)
        self.single_action_space = spaces.Discrete(4)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed if np.isscalar(seed) else seed[0]))
        td = self.env.reset()
        return td["observation"].cpu().numpy(), _info(td, batched=True)

    def step(self, actions):
        n, dev = self.num_envs, self.env.device
        action = torch.as_tensor(np.asarray(actions), device=dev).long().reshape(n)
        td = TensorDict({"action": action}, batch_size=[n], device=dev)
        out, after = self.env.step_and_maybe_reset(td)
        nxt = out["next"]
        terminated = nxt["terminated"].reshape(n).cpu().numpy()
        truncated = nxt["truncated"].reshape(n).cpu().numpy()
        done = terminated | truncated
        info = _info(nxt, batched=True)
        obs = nxt["observation"].cpu().numpy()
        if done.any():
            final = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = obs[i].copy()
            info["final_obs"], info["_final_obs"] = final, done.copy()
            obs = after["observation"].cpu().numpy()
        return obs, nxt["reward"].reshape(n).cpu().numpy().astype(np.float32), terminated, truncated, info


def register() -> None:
    """Register :data:`ENV_ID` (single and vector entry points); done on import, idempotent."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="permqn.envs.gym:CoverageGymEnv",
                           vector_entry_point="permqn.envs.gym:CoverageVectorEnv")


register()
