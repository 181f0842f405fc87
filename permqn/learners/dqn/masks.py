"""Action masks of the DQN: moves into a known obstacle, off the guide, or a dock away from the base.

The Q-network (:class:`permqn.learners.dqn.network.QNetwork`) lowers the values of masked actions by
:data:`MASK_PENALTY`; :class:`ActionMask` writes the same mask as ``"action_mask"`` for the
epsilon-greedy exploration. Every mask is read off the observation's full-resolution crop (the
robot's 4-neighbours), so it needs no world state. The ``*_channel`` helpers give the observation
channel each option of a config reads (``None`` when the option is off).
"""

from __future__ import annotations

import functools
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.config import Config
from permqn.common.errors import InputError
from permqn.world.observation import crop_neighbour_pixels


#: Subtracted from the value of a move into a known obstacle when masking is on: far below any
#: return, so the greedy policy, the bootstrap ``max`` and double-DQN's argmax all skip such moves.
MASK_PENALTY = 1.0e4


def neighbour_values(observation: torch.Tensor, channel: int) -> torch.Tensor:
    """``[*, 4]``: one channel of the full-resolution crop at the robot's 4-neighbours, in action
    order (up, down, left, right)."""
    L = observation.shape[-1]
    # one index_select on the channel's flattened pixels (cheaper per call than advanced indexing)
    return observation.select(-3, channel).flatten(-2).index_select(-1, _neighbour_index(L, observation.device))


@functools.lru_cache(maxsize=16)
def _neighbour_index(L: int, device: torch.device) -> torch.Tensor:
    """Flat pixel indices of the ``L x L`` crop centre's 4-neighbours (built once per crop size and device)."""
    return torch.tensor(crop_neighbour_pixels(L), device=device)


def blocked_moves(observation: torch.Tensor, obstacle_channel: int) -> torch.Tensor:
    """Bool ``[*, 4]``: the neighbour in each action's direction (up, down, left, right) is a
    known obstacle or off the map, read off the full-resolution crop's obstacle channel."""
    return neighbour_values(observation, obstacle_channel) == 255


def blocked_actions(observation: torch.Tensor, obstacle_channel: int, n_actions: int = 4,
                    base_channel: Optional[int] = None) -> torch.Tensor:
    """Bool ``[*, n_actions]``: :func:`blocked_moves`, and with a fifth action (dock) whether the
    robot is away from its base (the ``s1/base`` pixel at the crop's centre is not set)."""
    blocked = blocked_moves(observation, obstacle_channel)
    if n_actions <= 4:
        return blocked
    h = observation.shape[-1] // 2
    if base_channel is None:
        away = torch.zeros_like(blocked[..., :1])
    else:
        away = (observation[..., base_channel, h, h] != 255)[..., None]
    return torch.cat([blocked, away], -1)


def guide_moves_of(observation: torch.Tensor, guide_channel: int) -> torch.Tensor:
    """Bool ``[*, 4]``: the moves (up, down, left, right) the ``guide`` channel marks."""
    return neighbour_values(observation, guide_channel) == 255


def off_guide(observation: torch.Tensor, guide_channel: int, n_actions: int = 4,
              home_guide_channel: Optional[int] = None) -> torch.Tensor:
    """Bool ``[*, n_actions]``: the moves the ``guide`` channel does not mark, where it marks at
    least one (with nothing left to reach no move is ruled out); a fifth action (dock) never.
    With ``home_guide_channel`` the moves that channel marks (towards the base) are not ruled out
    either: the allowed moves are the guide's and the way home's."""
    g = guide_moves_of(observation, guide_channel)
    if home_guide_channel is not None:
        g = g | (neighbour_values(observation, home_guide_channel) == 255)
    off = ~g & g.any(-1, keepdim=True)
    if n_actions > 4:
        off = torch.cat([off, torch.zeros_like(off[..., :1])], -1)
    return off


def env_n_actions(cfg: Config) -> int:
    """The action count of the training env of ``cfg`` (5 with the dock)."""
    return 5 if (cfg.env.dock or cfg.env.recharge > 0) else 4


def _guide_index(cfg: Config, key: str, problem: str) -> int:
    """The ``guide`` channel's index in the observation of ``cfg`` (``key`` names the option that
    needs it, for the error when ``env.obs_guide`` is off)."""
    if not cfg.env.obs_guide:
        raise InputError(key, problem)
    from permqn.envs.coverage import observation_channels

    return observation_channels(cfg.env.obs_scales, cfg.env.obs_global, True).index("guide")


def guide_action_channel(cfg: Config) -> Optional[int]:
    """The ``guide`` channel index when ``dqn.guide_actions`` is on, else ``None``."""
    if not cfg.dqn.guide_actions:
        return None
    return _guide_index(cfg, "dqn.guide_actions", "needs env.obs_guide: true")


def home_guide_action_channel(cfg: Config) -> Optional[int]:
    """The ``home_guide`` channel index when ``dqn.guide_actions`` and ``env.obs_home_guide`` are on
    (a mission model chooses among the guide's moves and the way home's), else ``None``."""
    if not (cfg.dqn.guide_actions and cfg.env.obs_home_guide):
        return None
    from permqn.envs.coverage import observation_channels

    e = cfg.env
    return len(observation_channels(e.obs_scales, e.obs_global, e.obs_guide, e.obs_home))


def guide_channel(cfg: Config) -> Optional[int]:
    """The ``guide`` channel index when ``dqn.eval_breaker`` is ``guide``, else ``None``."""
    if cfg.dqn.eval_breaker != "guide":
        return None
    return _guide_index(cfg, "dqn.eval_breaker", "'guide' needs env.obs_guide: true")


def obstacle_channel(cfg: Config) -> Optional[int]:
    """The ``s1/obstacle`` channel index when ``dqn.mask_known_obstacles`` is on, else ``None``."""
    if not cfg.dqn.mask_known_obstacles:
        return None
    from permqn.envs.coverage import observation_channels

    names = observation_channels(cfg.env.obs_scales, cfg.env.obs_global, cfg.env.obs_guide)
    if "s1/obstacle" not in names:
        raise InputError("dqn.mask_known_obstacles", "needs 1 in env.obs_scales (the full-resolution crop)")
    return names.index("s1/obstacle")


def base_channel(cfg: Config) -> Optional[int]:
    """The ``s1/base`` channel index for the dock mask (5 actions, masking on), else ``None``."""
    if env_n_actions(cfg) < 5 or not cfg.dqn.mask_known_obstacles:
        return None
    from permqn.envs.coverage import observation_channels

    names = observation_channels(cfg.env.obs_scales, cfg.env.obs_global, cfg.env.obs_guide, cfg.env.obs_home)
    return names.index("s1/base") if "s1/base" in names else None


class ActionMask(TensorDictModuleBase):
    """Writes ``"action_mask"`` so exploration skips what the network masks: moves into a known
    obstacle (``obstacle_channel``) and, with ``guide_channel``, moves the guide does not mark."""

    def __init__(self, obstacle_channel: Optional[int], n_actions: int = 4, base_channel: Optional[int] = None,
                 guide_channel: Optional[int] = None, home_guide_channel: Optional[int] = None):
        super().__init__()
        self.channel = None if obstacle_channel is None else int(obstacle_channel)
        self.n_actions, self.base_channel, self.guide_channel = int(n_actions), base_channel, guide_channel
        self.home_guide_channel = home_guide_channel
        self.in_keys, self.out_keys = ["observation"], ["action_mask"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get("observation")
        mask = torch.ones(*obs.shape[:-3], self.n_actions, dtype=torch.bool, device=obs.device)
        if self.channel is not None:
            mask &= ~blocked_actions(obs, self.channel, self.n_actions, self.base_channel)
        if self.guide_channel is not None:
            mask &= ~off_guide(obs, self.guide_channel, self.n_actions, self.home_guide_channel)
        td.set("action_mask", mask | ~mask.any(-1, keepdim=True))
        return td
