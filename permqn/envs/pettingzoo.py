"""PettingZoo entry point: one team of robots as a :class:`pettingzoo.ParallelEnv` (docs/teams.md).

:class:`TeamParallelEnv` wraps a :class:`permqn.envs.team.TeamEnv` of one team (``batch_size=(1,)``)
through its public interface. Agents ``robot_0`` .. ``robot_{K-1}``; each observation is a dict of
``"observation"`` (uint8 ``[2, L, L]``, the TeamEnv's) and ``"action_mask"`` (int8
``[n_actions]``); actions ``Discrete(4)`` (or 5 with a mission's dock); rewards as the TeamEnv's.
The episode is the team's: every agent terminates (or is truncated) at the same step, when the
team's episode ends; a robot whose own episode ended before stays an agent whose actions are
ignored. ``infos`` hold each robot's position, battery and the team's coverage. Keyword
arguments are :class:`~permqn.envs.team.TeamEnv`'s. PettingZoo is the optional extra
``permqn[pettingzoo]``.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
import torch

try:
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError("permqn.envs.pettingzoo needs PettingZoo: pip install 'permqn[pettingzoo]'") from err

from permqn.envs.team import TeamEnv

__all__ = ["TeamParallelEnv", "parallel_env"]


class TeamParallelEnv(ParallelEnv):
    """One team of ``robots`` robots on ``map_source`` as a PettingZoo parallel env.

    Args:
        map_source: as :class:`permqn.envs.team.TeamEnv` (a map file, an array, a RandomMaps).
        robots: robots in the team.
        **kwargs: further :class:`~permqn.envs.team.TeamEnv` arguments (not ``batch_size``).
    """

    metadata = {"name": "permqn_team_v0", "render_modes": []}

    def __init__(self, map_source: Any = "permqn/data/maps/random-32-32-20.map", robots: int = 2, **kwargs: Any):
        self.env = TeamEnv(map_source, robots=robots, batch_size=(1,), **kwargs)
        K, L, n = self.env.K, self.env.obs_crop, self.env.n_actions
        self.possible_agents = [f"robot_{k}" for k in range(K)]
        self.agents: list[str] = []
        self._obs_space = spaces.Dict({
            "observation": spaces.Box(0, 255, shape=(2, L, L), dtype=np.uint8),
            "action_mask": spaces.Box(0, 1, shape=(n,), dtype=np.int8),
        })
        self._act_space = spaces.Discrete(n)
        self._td = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _outputs(self, td) -> tuple[dict, dict]:
        a = td["agents"]
        obs_t = a["observation"][0].cpu().numpy()
        mask = a["action_mask"][0].cpu().numpy().astype(np.int8)
        pos, battery = a["position"][0].tolist(), a["battery"][0, :, 0].tolist()
        cov = float(td["coverage"][0, 0])
        obs = {agent: {"observation": obs_t[k], "action_mask": mask[k]} for k, agent in enumerate(self.possible_agents)}
        infos = {agent: {"position": tuple(pos[k]), "battery": battery[k], "coverage": cov}
                 for k, agent in enumerate(self.possible_agents)}
        return obs, infos

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None) -> tuple[dict, dict]:
        if seed is not None:
            self.env.set_seed(int(seed))
        self._td = self.env.reset()
        self.agents = list(self.possible_agents)
        return self._outputs(self._td)

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        """Actions by agent name; a missing agent's action is 0 (ignored for a robot that is out)."""
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        a = torch.tensor([int(actions.get(agent, 0)) for agent in self.possible_agents], dtype=torch.long)
        td = self.env.fast_step(a.view(1, -1))
        self._td = td
        obs, infos = self._outputs(td)
        reward = td["agents", "reward"][0, :, 0].tolist()
        term, trunc = bool(td["terminated"][0, 0]), bool(td["truncated"][0, 0])
        rewards = {agent: float(reward[k]) for k, agent in enumerate(self.possible_agents)}
        terminations = dict.fromkeys(self.possible_agents, term)
        truncations = dict.fromkeys(self.possible_agents, trunc)
        if term or trunc:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> TeamParallelEnv:
    """PettingZoo's customary constructor name: :class:`TeamParallelEnv` (``**kwargs``)."""
    return TeamParallelEnv(**kwargs)
