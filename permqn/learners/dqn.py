"""Neural PERM-QN: a map-size independent CNN Q-network trained with torchrl (docs/spec.md#learners).

Pieces, all torchrl / tensordict components:

* :class:`QNetwork` -- a small CNN over the env's ``"observation"`` (uint8 ``[C, L, L]``: robot-centred
  crops at several scales plus a pooled global view, see :mod:`permqn.envs.coverage` and ``docs/research/neural.md``).
  The input size depends on the view settings only, never on the map, so one network runs on 16x16
  and on 256x256 maps.
* :func:`build_learner` -- the network inside a :class:`~torchrl.modules.QValueActor`,
  :class:`~torchrl.objectives.DQNLoss` (double DQN optional), a target network
  (:class:`~torchrl.objectives.SoftUpdate` or :class:`~torchrl.objectives.HardUpdate`), Adam and
  gradient clipping; :func:`learner_update` is one gradient step.
* :func:`make_replay_buffer` -- ``replay.sampler``: ``perm`` (the paper's Eq 11 priority through
  :func:`permqn.paper.replay.make_perm_replay_buffer`), ``td`` (torchrl's ``PrioritizedSampler`` on |TD error|)
  or ``uniform``; :func:`transition_priorities` computes Eq 11 for a collected batch.
* :class:`StagnationEpsilon` -- an optional loop breaker of the greedy policy (random action with
  probability ``dqn.eval_epsilon`` while the robot stagnates).
* :func:`train` -- the training loop (a torchrl ``Collector`` over the batched env, epsilon-greedy,
  the trajectory memory of :mod:`permqn.paper.memory` as a policy module, periodic greedy evaluation,
  TensorBoard, checkpoints, resume) and :func:`policy_from_checkpoint` for ``eval.py``.

Every default value is ours (the paper's parameter tables are not in the text we implement).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import distance_loss

from permqn.common import checkpoint
from permqn.common.config import Config, from_dict, to_dict
from permqn.common.errors import InputError
from permqn.world.missions import HOME_SPARE_SCALE
from permqn.world.observation import crop_neighbour_pixels

#: Keys a stored transition keeps (what DQNLoss needs, plus the replay priority).
TRANSITION_KEYS = (
    "observation", "action", ("next", "observation"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"),
)
#: Base priority of the ``td`` sampler's fallback (see :func:`make_replay_buffer`); ours.
TD_FALLBACK_BASE = 0.1
#: Reward parts summed per episode for logging.
REWARD_PARTS = ("reward", "r_coverage", "r_energy", "r_path", "r_penalty", "r_terminal", "r_shaping")


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


class QNetwork(nn.Module):
    """CNN Q-network: uint8 observation ``[*, C, L, L]`` -> Q-values ``[*, n_actions]``.

    The first conv keeps the ``L x L`` resolution (3x3, padding 1); every later conv halves it
    (3x3, stride 2, padding 1); an MLP with one hidden layer maps the flattened features to the
    four action values. The input size depends only on ``C`` and ``L`` (the env's view settings),
    so the network is independent of the map size. Observations are scaled from 0-255 to 0-1.

    Args:
        in_channels: observation channels ``C``.
        crop: view side ``L``.
        channels: output channels of each conv layer (ours: ``[32, 64, 64]``).
        hidden: hidden width of the MLP head (ours: 256).
        n_actions: number of actions (4: up, down, left, right).
        mask_channel: index of the ``s1/obstacle`` channel: if given, the values of moves into a
            known obstacle (or off the map) are lowered by ``MASK_PENALTY`` (ours, see
            ``DQNConfig.mask_known_obstacles``).
        dueling: a dueling head (Wang et al., 2016): ``Q = V + A - mean(A)`` from two MLP streams
            of width ``hidden`` (``dqn.dueling``).
        base_channel: index of the ``s1/base`` channel: with 5 actions and masking on, the dock's
            value is lowered by ``MASK_PENALTY`` away from the base (the robot knows where its base
            is; a dock elsewhere only wastes a step). Ours, docs/missions.md.
        ignore: input channels the network does not read (zeroed; ``dqn.ignore_channels``).
        guide_mask_channel: index of the ``guide`` channel: if given, the values of moves the guide
            does not mark are lowered by ``MASK_PENALTY`` (when it marks any; ``dqn.guide_actions``).
        home_guide_channel: index of the ``home_guide`` channel (a mission model with
            ``dqn.guide_actions``): the moves it marks (a shortest known path home) are allowed too,
            so the network itself decides when to turn home (:func:`off_guide`).
    """

    def __init__(self, in_channels: int, crop: int, channels=(32, 64, 64), hidden: int = 256, n_actions: int = 4,
                 mask_channel: Optional[int] = None, dueling: bool = False, base_channel: Optional[int] = None,
                 ignore: Sequence[int] = (), guide_mask_channel: Optional[int] = None,
                 home_guide_channel: Optional[int] = None):
        super().__init__()
        if not channels:
            raise ValueError("QNetwork needs at least one conv layer")
        layers: list[nn.Module] = []
        c_in, side = int(in_channels), int(crop)
        for i, c_out in enumerate(channels):
            stride = 1 if i == 0 else 2
            layers += [nn.Conv2d(c_in, int(c_out), 3, stride=stride, padding=1), nn.ReLU()]
            c_in = int(c_out)
            side = (side + 2 - 3) // stride + 1
        self.features = nn.Sequential(*layers)
        flat = c_in * side * side
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(flat, int(hidden)), nn.ReLU(), nn.Linear(int(hidden), n_actions))
        self.value_head = None
        if dueling:
            self.value_head = nn.Sequential(nn.Flatten(), nn.Linear(flat, int(hidden)), nn.ReLU(), nn.Linear(int(hidden), 1))
        self.in_channels, self.crop = int(in_channels), int(crop)
        self.mask_channel = mask_channel
        self.base_channel = base_channel
        self.n_actions = int(n_actions)
        self.guide_mask_channel = guide_mask_channel
        self.home_guide_channel = home_guide_channel
        keep = None
        if ignore:
            keep = torch.ones(int(in_channels), 1, 1)
            keep[list(ignore)] = 0.0
        self.register_buffer("ignore", keep, persistent=False)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        lead = observation.shape[:-3]
        x = observation.reshape(-1, *observation.shape[-3:]).float() / 255.0
        if self.ignore is not None:
            x = x * self.ignore
        f = self.features(x)
        q = self.head(f)
        if self.value_head is not None:
            q = self.value_head(f) + q - q.mean(-1, keepdim=True)
        q = q.reshape(*lead, -1)
        if self.mask_channel is not None:
            q = q - MASK_PENALTY * blocked_actions(observation, self.mask_channel, self.n_actions,
                                                   self.base_channel).to(q.dtype)
        if self.guide_mask_channel is not None:
            q = q - MASK_PENALTY * off_guide(observation, self.guide_mask_channel, self.n_actions,
                                             self.home_guide_channel).to(q.dtype)
        return q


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


def env_obs_kwargs(cfg: Config) -> dict:
    """The observation settings a checkpoint stores, so evaluation builds a matching env; for a
    mission model also the action set and the mission channels (``dock``, ``obs_home``,
    ``obs_home_guide``: only when one is on, so older checkpoints keep their four keys)."""
    out = {"obs_crop": int(cfg.env.obs_crop), "obs_scales": [int(s) for s in cfg.env.obs_scales],
           "obs_global": bool(cfg.env.obs_global), "obs_guide": bool(cfg.env.obs_guide)}
    e = cfg.env
    dock = bool(e.dock or e.recharge > 0)
    if dock or e.obs_home or e.obs_home_guide:
        out.update(dock=dock, obs_home=bool(e.obs_home), obs_home_guide=bool(e.obs_home_guide))
    if e.obs_home_guide and float(e.home_spare_steps) != HOME_SPARE_SCALE:  # older checkpoints: the default
        out["home_spare_steps"] = float(e.home_spare_steps)
    if e.obs_home_closer:
        out["obs_home_closer"] = True
    return out


def env_n_actions(cfg: Config) -> int:
    """The action count of the training env of ``cfg`` (5 with the dock)."""
    return 5 if (cfg.env.dock or cfg.env.recharge > 0) else 4


def base_channel(cfg: Config) -> Optional[int]:
    """The ``s1/base`` channel index for the dock mask (5 actions, masking on), else ``None``."""
    if env_n_actions(cfg) < 5 or not cfg.dqn.mask_known_obstacles:
        return None
    from permqn.envs.coverage import observation_channels

    names = observation_channels(cfg.env.obs_scales, cfg.env.obs_global, cfg.env.obs_guide, cfg.env.obs_home)
    return names.index("s1/base") if "s1/base" in names else None


def make_qnet(cfg: Config, n_channels: int, n_actions: Optional[int] = None,
              channel_names: Optional[Sequence[str]] = None) -> QNetwork:
    """The :class:`QNetwork` of a config for an observation with ``n_channels`` channels (named
    ``channel_names``: needed for ``dqn.ignore_channels``)."""
    ignore = []
    for name in cfg.dqn.ignore_channels:
        if channel_names is None or name not in channel_names:
            raise InputError("dqn.ignore_channels", f"{name!r} is not a channel of the observation")
        ignore.append(list(channel_names).index(name))
    return QNetwork(n_channels, cfg.env.obs_crop, cfg.dqn.channels, cfg.dqn.hidden,
                    n_actions=env_n_actions(cfg) if n_actions is None else n_actions,
                    mask_channel=obstacle_channel(cfg), dueling=cfg.dqn.dueling, base_channel=base_channel(cfg),
                    ignore=ignore, guide_mask_channel=guide_action_channel(cfg),
                    home_guide_channel=home_guide_action_channel(cfg))


def qnet_from_checkpoint(cfg: Config, ckpt: dict, path, n_channels: int,
                         channel_names: Optional[Sequence[str]] = None) -> nn.Module:
    """The network of a ``kind: dqn`` checkpoint with its weights loaded, in eval mode: a
    :class:`QNetwork`, or a :class:`permqn.learners.ensemble.QEnsemble` of ``ckpt["ensemble"]`` of
    them. Weights that do not fit are a one-line :class:`InputError` naming ``path``."""
    make = lambda: make_qnet(cfg, n_channels, env_n_actions(cfg), channel_names)  # noqa: E731
    k = int(ckpt.get("ensemble", 0) or 0)
    if k:
        from permqn.learners.ensemble import QEnsemble

        qnet = QEnsemble([make() for _ in range(k)])
    else:
        qnet = make()
    try:
        qnet.load_state_dict(ckpt["qnet"])
    except RuntimeError as err:
        raise InputError(path, f"weights do not fit the network ({str(err).splitlines()[0][:100]})") from None
    return qnet.eval()


def single_network_state(ckpt: dict, path) -> dict:
    """``ckpt["qnet"]`` of a single-network checkpoint (what training can start from); an ensemble
    checkpoint is a one-line :class:`InputError` (it evaluates, it is not trained on)."""
    if ckpt.get("ensemble"):
        raise InputError(path, f"an ensemble of {ckpt['ensemble']} networks cannot be trained on; start from one of its members")
    return ckpt["qnet"]


def init_from_checkpoint(qnet: QNetwork, path, channel_names: list) -> dict:
    """Start ``qnet`` from the weights of the ``kind: dqn`` checkpoint ``path`` (``dqn.init_from``).

    Every parameter of equal shape is copied; the first conv's input channels are matched by name
    (a channel the checkpoint lacks starts at 0, so the copied network computes what it did); the
    last layer is copied row by row for the actions both have (a new action, the dock, keeps its
    fresh initialisation). Returns ``{"copied": [...], "partial": [...]}`` (parameter names).
    """
    from permqn.common.checkpoint import read_checkpoint
    from permqn.common.names import model_path

    path = model_path(path, "dqn.init_from")  # a shipped model's name or a path
    ckpt = read_checkpoint(path)
    if ckpt.get("kind") != "dqn" or "qnet" not in ckpt:
        raise InputError(path, "dqn.init_from: not a dqn checkpoint")
    src = single_network_state(ckpt, path)
    src_names = list(ckpt.get("channel_names", []))
    own = qnet.state_dict()
    first = next(k for k in own if k.startswith("features.") and k.endswith(".weight"))
    out = {"copied": [], "partial": []}
    with torch.no_grad():
        for k, v in own.items():
            if k not in src:
                continue
            w = src[k]
            if w.shape == v.shape and not (k == first and src_names != list(channel_names)):
                v.copy_(w)
                out["copied"].append(k)
            elif k == first and w.shape[0] == v.shape[0] and w.shape[2:] == v.shape[2:]:
                v.zero_()
                for j, name in enumerate(channel_names):
                    if name in src_names:
                        v[:, j].copy_(w[:, src_names.index(name)])
                out["partial"].append(k)
            elif w.dim() >= 1 and w.shape[1:] == v.shape[1:] and w.shape[0] < v.shape[0]:
                v[: w.shape[0]].copy_(w)  # the output layer: the actions both have
                out["partial"].append(k)
    return out


def make_actor(qnet: QNetwork, env) -> TensorDictModuleBase:
    """``qnet`` in a :class:`~torchrl.modules.QValueActor` (writes ``action_value`` and ``action``)."""
    from torchrl.modules import QValueActor

    return QValueActor(qnet, in_keys=["observation"], spec=env.full_action_spec_unbatched)


# ----------------------------------------------------------------------------------------------
# Learner
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Learner:
    """What one DQN gradient step needs (built by :func:`build_learner`)."""

    qnet: QNetwork
    actor: TensorDictModuleBase
    loss: Any
    optimizer: torch.optim.Optimizer
    updater: Any
    grad_clip: float


def build_learner(cfg: Config, env, device: torch.device | str = "cpu") -> Learner:
    """Q-network, QValueActor, DQNLoss (target network, ``dqn.double_dqn``), target updater, Adam.

    ``dqn.fused_forward`` (with double DQN) uses :class:`FusedDQNLoss` instead of torchrl's
    ``DQNLoss`` (same loss, one online forward over the observation and the next observation).
    With ``dqn.n_step > 1`` the stored transitions carry ``steps_to_next_obs``
    (:func:`n_step_transitions`) and the TD(0) estimator discounts the bootstrap by ``gamma ** k``.

    Args:
        cfg: the run config (``dqn`` group; ``replay.importance_weights`` only matters through the
            sampled ``priority_weight`` key, which DQNLoss uses when present).
        env: a :class:`~permqn.envs.coverage.CoverageEnv` (for the observation size and the action spec).
        device: where the networks live.
    """
    from torchrl.objectives import HardUpdate, SoftUpdate

    d = cfg.dqn
    qnet = make_qnet(cfg, env.n_channels, env.missions.n_actions, env.channel_names).to(device)
    actor = make_actor(qnet, env).to(device)
    loss_cls = FusedDQNLoss if (d.fused_forward and d.double_dqn) else DQNLoss
    loss = loss_cls(actor, loss_function=d.loss, delay_value=True, double_dqn=d.double_dqn)
    loss.make_value_estimator(gamma=d.gamma)
    if d.target_update == "soft":
        updater = SoftUpdate(loss, tau=d.tau)
    else:
        updater = HardUpdate(loss, value_network_update_interval=d.target_update_interval)
    optimizer = torch.optim.Adam(loss.parameters(), lr=d.lr)
    return Learner(qnet, actor, loss, optimizer, updater, float(d.grad_clip))


class FusedDQNLoss(DQNLoss):
    """torchrl's double-DQN loss with ONE online forward over ``cat(obs, next_obs)``.

    ``DQNLoss`` runs the online network on the observation (with gradient) and again on the
    next observation (double DQN's argmax, no gradient), then the target network on the next
    observation. Here the two online calls are one call on the concatenated batch (the next
    half is detached); the target call is unchanged, as are the TD(0) estimator
    (``steps_to_next_obs`` for n-step), ``td_error`` and ``priority_weight``. Same loss value
    (``tests/test_dqn.py``). On a CPU this is *slower* (the conv weight gradient is computed over
    the whole doubled batch); on a GPU it saves a launch sequence; measured by
    ``bench/train_throughput.py``. Categorical actions only (ours).
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        obs_key = "observation"
        obs, nobs = tensordict.get(obs_key), tensordict.get(("next", obs_key))
        n = obs.shape[0]
        both = TensorDict({obs_key: torch.cat([obs, nobs])}, batch_size=[2 * n])
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(both)
        q = both.get(self.tensor_keys.action_value)
        action = tensordict.get(self.tensor_keys.action).reshape(n, 1).long()
        pred_val_index = q[:n].gather(-1, action).squeeze(-1)
        next_action = q[n:].detach().argmax(-1, keepdim=True)
        nxt = TensorDict({obs_key: nobs}, batch_size=[n])
        with self.target_value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(nxt)
        next_value = nxt.get(self.tensor_keys.action_value).gather(-1, next_action)
        target_value = self.value_estimator.value_estimate(
            tensordict.clone(False), target_params=self.target_value_network_params, next_value=next_value,
        ).squeeze(-1)
        with torch.no_grad():
            priority = (pred_val_index - target_value).pow(2).unsqueeze(-1)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)
        loss = distance_loss(pred_val_index, target_value, self.loss_function)
        weights = None
        if self.use_prioritized_weights in (True, "auto") and self.tensor_keys.priority_weight in tensordict.keys():
            weights = tensordict.get(self.tensor_keys.priority_weight)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        td_out = TensorDict(loss=loss)
        self._clear_weakrefs(tensordict, td_out, "value_network_params", "target_value_network_params")
        return td_out


def learner_update(learner: Learner, batch: TensorDictBase) -> dict:
    """One gradient step on ``batch`` (DQNLoss, clipped gradient norm, Adam, target update).

    ``batch`` gets ``td_error`` written (by DQNLoss), for priority updates.

    Returns:
        ``{"loss": float, "grad_norm": float}`` (the loss before the step).
    """
    out = learner.loss(batch)
    loss = out["loss"]
    learner.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for g in learner.optimizer.param_groups for p in g["params"]]
    norm = torch.nn.utils.clip_grad_norm_(params, learner.grad_clip)
    learner.optimizer.step()
    learner.updater.step()
    return {"loss": float(loss.detach()), "grad_norm": float(norm)}


# ----------------------------------------------------------------------------------------------
# Replay
# ----------------------------------------------------------------------------------------------


def transition_priorities(data: TensorDictBase, replay_cfg) -> torch.Tensor:
    """The paper's priority (Eqs 11-12) of every transition of a collected ``[B, T]`` batch.

    ``explored`` = cells covered and ``path_length`` = path so far after the transition,
    ``R_multi`` = :func:`permqn.paper.replay.window_returns` over the next ``replay.n_step`` rewards, cut at
    the episode's end; the last ``n_step - 1`` steps of a batch that did not end get shortened
    windows (the next batch is not waited for: a small, documented bias). Negative priorities are
    clipped to ``replay.epsilon`` by the sampler.

    Returns:
        float ``[B, T]``.
    """
    from permqn.paper.replay import perm_priority, window_returns

    nxt = data["next"]
    shape = data.shape
    rewards = nxt["reward"].reshape(shape).float()
    done = nxt["done"].reshape(shape)
    r_multi = window_returns(rewards, done, replay_cfg.gamma, replay_cfg.n_step)
    return perm_priority(
        nxt["n_visited"].reshape(shape).float(), nxt["path_length"].reshape(shape).float(), r_multi,
        nxt["step_count"].reshape(shape).float(), replay_cfg.time_decay, replay_cfg.epsilon,
    ).float()


def make_replay_buffer(replay_cfg, seed: int = 0):
    """The replay buffer of ``replay.sampler``.

    * ``perm``: :func:`permqn.paper.replay.make_perm_replay_buffer` (Eq 11 priority stored under
      ``"priority"``, Eq 13 sampling, Algorithm 2's full-buffer rule; ``replay.td_error_mix`` and
      ``replay.importance_weights`` as documented there).
    * ``td``: torchrl's ``PrioritizedSampler`` (alpha 0.6, beta 0.4, |TD error| priorities). It needs
      torchrl's C++ segment trees; where they are not available (as in our build) the fallback is
      :class:`permqn.paper.replay.PERMPrioritySampler` with a constant stored priority
      :data:`TD_FALLBACK_BASE` and ``td_error_mix = 1``, i.e. sampling proportional to
      ``0.1 + |TD error|`` (alpha 1), with a ring-buffer writer.
    * ``uniform``: ring buffer, uniform sampling.

    Returns:
        ``(buffer, kind)`` where ``kind`` is ``"perm"``, ``"td"``, ``"td_fallback"`` or ``"uniform"``.
    """
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    gen = torch.Generator().manual_seed(int(seed))
    cap, bs = int(replay_cfg.capacity), int(replay_cfg.batch_size)
    if replay_cfg.sampler == "perm":
        from permqn.paper.replay import make_perm_replay_buffer

        rb = make_perm_replay_buffer(
            cap, bs, generator=gen, epsilon=replay_cfg.epsilon, td_error_mix=replay_cfg.td_error_mix,
            importance_weights=replay_cfg.importance_weights,
        )
        return rb, "perm"
    if replay_cfg.sampler == "td":
        try:
            from torchrl.data import PrioritizedSampler

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sampler = PrioritizedSampler(cap, alpha=0.6, beta=0.4)
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), sampler=sampler, batch_size=bs,
                                        priority_key="td_error", generator=gen)
            return rb, "td"
        except RuntimeError:
            from permqn.paper.replay import PERMPrioritySampler

            sampler = PERMPrioritySampler(cap, epsilon=1e-6, td_error_mix=1.0,
                                          importance_weights=replay_cfg.importance_weights)
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), sampler=sampler, batch_size=bs,
                                        priority_key="td_error", generator=gen)
            return rb, "td_fallback"
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), batch_size=bs, generator=gen)
    return rb, "uniform"


def n_step_transitions(data: TensorDictBase, gamma: float, n: int) -> TensorDictBase:
    """n-step transitions (Sutton, 1988) of a collected ``[B, T]`` batch, for the TD(0) estimator.

    For step ``t`` the window is ``k = min(n, steps to the episode's end, T - t)`` steps long:
    ``reward = sum_{i<k} gamma**i r_{t+i}``; ``next`` (observation, done, terminated) is that of
    step ``t + k - 1``; ``steps_to_next_obs = k``, which DQNLoss's TD(0) estimator turns into the
    bootstrap discount ``gamma**k``. Windows are cut at the batch's end (the next batch is not
    waited for; a shorter window is still a valid target). We do not use torchrl's ``MultiStep``:
    it keeps the *first* step's done flags, so a window that runs into a terminal step bootstraps
    from the terminal observation.

    Args:
        data: ``[B, T]`` with ``("next", "reward" | "done" | "terminated" | "observation")``.
        gamma: the DQN discount.
        n: window length (1 returns ``data`` unchanged).

    Returns:
        A new ``[B, T]`` TensorDict with the same keys plus ``steps_to_next_obs`` (``[B, T, 1]``).
    """
    if n <= 1:
        return data
    B, T = data.shape
    nxt = data["next"]
    reward = nxt["reward"].reshape(B, T).float()
    done = nxt["done"].reshape(B, T)
    t = torch.arange(T)
    summed = torch.zeros(B, T)
    k = torch.zeros(B, T, dtype=torch.long)
    alive = torch.ones(B, T, dtype=torch.bool)  # window still open before adding step t + i
    for i in range(n):
        idx = (t + i).clamp_max(T - 1)
        ok = alive & (t + i < T)
        summed = summed + ok * (gamma ** i) * reward[:, idx]
        k = k + ok.long()
        alive = ok & ~done[:, idx]
    last = (t.expand(B, T) + k - 1)  # the step whose next state closes the window
    out = data.clone(False)
    out_next = out["next"]
    for key in ("observation", "done", "terminated"):
        v = nxt[key]
        gather_idx = last.reshape(B, T, *([1] * (v.ndim - 2))).expand_as(v)
        out_next.set(key, v.gather(1, gather_idx))
    out_next.set("reward", summed.reshape(nxt["reward"].shape).to(nxt["reward"].dtype))
    out.set("steps_to_next_obs", k.reshape(B, T, 1))
    return out


def _transitions(data: TensorDictBase, replay_cfg, kind: str, n_step: int = 1, gamma: float = 0.99) -> TensorDictBase:
    """The ``[B * T]`` transitions to store (only the keys the loss needs, plus priority); with
    ``n_step > 1`` as :func:`n_step_transitions` (``dqn.n_step``, ``dqn.gamma``)."""
    flat = data.select(*TRANSITION_KEYS)
    if n_step > 1:
        flat = n_step_transitions(flat, gamma, n_step)
    if kind == "perm":
        flat.set("priority", transition_priorities(data, replay_cfg))
    elif kind == "td_fallback":
        flat.set("priority", torch.full(data.shape, TD_FALLBACK_BASE))
    return flat.reshape(-1)


# ----------------------------------------------------------------------------------------------
# Policy modules
# ----------------------------------------------------------------------------------------------


class InitFlag(TensorDictModuleBase):
    """Writes ``is_init`` (``step_count == 0``: the first step of an episode) for the memory module."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["step_count"], ["is_init"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set("is_init", td.get("step_count").reshape(td.batch_size) == 0)
        return td


class StagnationEpsilon(TensorDictModuleBase):
    """Loop breaker: while the robot stagnates, replace the action by a random one with prob ``eps``.

    A deterministic greedy policy can cycle between a few cells (the observation barely changes).
    This module runs whatever the exploration type (it is part of the evaluated policy, and it is
    documented as such), uses :class:`permqn.paper.memory.StagnationDetector` (no new cell for ``window``
    steps, or a transition repeated more than ``repeat_limit`` times in the window) and a private
    seeded generator, so evaluations stay reproducible. ``eps = 0`` makes it a pass-through.

    Args:
        batch: number of envs.
        eps: random-action probability while stagnating.
        window: stagnation window (``memory.window``).
        repeat_limit: allowed repeats of one transition (``memory.repeat_limit``).
        seed: seed of the generator.
        obstacle_channel: the ``s1/obstacle`` channel when known-obstacle masking is on: the random
            action is then drawn among the moves not into a known obstacle (as the masked
            exploration of training), so breaking a loop does not cost bumps.
        guide_channel: the ``guide`` channel for ``dqn.eval_breaker: guide``: the replacement
            action is then drawn among the guide's moves (towards the nearest unknown or unvisited
            cell) instead of at random. Counted in ``overrides``.
        spare_channel: the ``home_spare`` plane of a mission model: the breaker then leaves the
            network alone while that plane is below 1 (fewer than ``env.home_spare_steps`` steps of
            energy to spare beyond the way home: the trip home has no new cells and must not be
            "broken") and when the network docks (ours, docs/missions.md).
    """

    def __init__(self, batch: int, eps: float, window: int = 10, repeat_limit: int = 3, seed: int = 0,
                 obstacle_channel: Optional[int] = None, guide_channel: Optional[int] = None,
                 spare_channel: Optional[int] = None):
        super().__init__()
        from permqn.paper.memory import StagnationDetector

        self.eps = float(eps)
        self.detector = StagnationDetector(batch, window, repeat_limit)
        self.prev_key = torch.full((batch,), -1, dtype=torch.long)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.obstacle_channel = obstacle_channel
        self.guide_channel = guide_channel
        self.spare_channel = spare_channel
        self.overrides = 0  # actions replaced so far (for reporting)
        self.in_keys, self.out_keys = ["action", "state", "new_cell", "step_count"], ["action"]
        if obstacle_channel is not None or guide_channel is not None or spare_channel is not None:
            self.in_keys = self.in_keys + ["observation"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.eps <= 0:
            return td
        action = td.get("action")
        b = self.prev_key.numel()
        flat = action.reshape(-1).long().cpu()
        init = (td.get("step_count").reshape(-1) == 0).cpu()
        new_cell = td.get("new_cell").reshape(-1).bool().cpu()
        prev = self.prev_key
        if bool(init.any()):  # episodes that start: no history
            self.detector.reset(init)
            prev = torch.where(init, torch.full_like(self.prev_key, -1), self.prev_key)
            new_cell = new_cell | init
        stag = self.detector.update(new_cell, prev)
        rand = torch.rand(b, generator=self.gen) < self.eps
        if self.spare_channel is not None:
            obs = td.get("observation")
            h = obs.shape[-1] // 2
            low = obs[..., self.spare_channel, h, h].reshape(b).cpu() < 255
            rand = rand & ~low & (flat < 4)
        if self.guide_channel is not None:
            allowed = guide_moves_of(td.get("observation"), self.guide_channel).reshape(b, 4).cpu()
        elif self.obstacle_channel is not None:
            allowed = ~blocked_moves(td.get("observation"), self.obstacle_channel).reshape(b, 4).cpu()
        else:
            allowed = torch.ones(b, 4, dtype=torch.bool)
        allowed = allowed | ~allowed.any(-1, keepdim=True)
        rnd_action = torch.multinomial(allowed.float(), 1, generator=self.gen).reshape(b)
        self.overrides += int((stag & rand & (rnd_action != flat)).sum())
        final = torch.where(stag & rand, rnd_action, flat)
        self.prev_key = td.get("state").reshape(-1).long().cpu() * 4 + final
        td.set("action", final.to(action.device, action.dtype).reshape(action.shape))
        return td


def _signature_fn(channel_names: list) -> Callable[[TensorDictBase], torch.Tensor]:
    """Eq 15 query vector of the memory: the visited fraction of the global (else coarsest) view.

    A fixed-size, map-size independent picture of where the episode has been, read off the
    observation (no ``known_map`` needed).
    """
    name = "global/visited" if "global/visited" in channel_names else [n for n in channel_names if n.endswith("/visited")][-1]
    # a partial of a module-level function, not a closure: collector workers receive it pickled
    return functools.partial(_channel_signature, channel_names.index(name))


def _channel_signature(idx: int, td: TensorDictBase) -> torch.Tensor:
    obs = td.get("observation")
    return obs[..., idx, :, :].float().flatten(-2) / 255.0


def make_memory_module(cfg: Config, batch: int, channel_names: list, memory=None):
    """:class:`permqn.paper.memory.MemoryRecallModule` for ``batch`` envs (``memory.enabled`` switches it)."""
    from permqn.paper.memory import MemoryRecallModule, StagnationDetector, TrajectoryMemory

    m = cfg.memory
    if memory is None:
        memory = TrajectoryMemory(m.capacity, m.mu, m.retrieve_k, replace=m.replace)
    detector = StagnationDetector(batch, m.window, m.repeat_limit)
    return MemoryRecallModule(memory, detector, enabled=m.enabled, signature_fn=_signature_fn(channel_names))


class _TrajectoryRecorder:
    """Collects each env's (state, position, action) across collector batches; finished episodes go
    to the trajectory memory (Eq 16 stats: success = coverage >= 0.99, efficiency = coverage per
    energy fraction used, path length)."""

    def __init__(self, batch: int, memory, signature_fn):
        self.parts: list[list] = [[] for _ in range(batch)]
        self.memory, self.signature_fn = memory, signature_fn

    def feed(self, data: TensorDictBase) -> None:
        done = data["next", "done"].reshape(data.shape)
        for b in range(data.shape[0]):
            seg = data[b]
            ends = done[b].nonzero().reshape(-1).tolist()
            start = 0
            for t in ends:
                self.parts[b].append(seg[start: t + 1].select("state", "position", "action"))
                self._finish(b, seg[t])
                start = t + 1
            if start < seg.shape[0]:
                self.parts[b].append(seg[start:].select("state", "position", "action"))

    def _finish(self, b: int, last: TensorDictBase) -> None:
        parts, self.parts[b] = self.parts[b], []
        traj = torch.cat(parts) if len(parts) > 1 else parts[0]
        nxt = last["next"]
        states = torch.cat([traj["state"].reshape(-1), nxt["state"].reshape(1)])
        positions = torch.cat([traj["position"].reshape(-1, 2), nxt["position"].reshape(1, 2)])
        actions = torch.cat([traj["action"].reshape(-1), torch.full((1,), -1, dtype=torch.long)])
        cov = float(nxt["coverage"].reshape(-1)[0])
        used = max(float(nxt["energy_used"].reshape(-1)[0]), 1e-6)
        self.memory.add(states.cpu(), positions.cpu(), actions.cpu(), float(cov >= 0.99), cov / used,
                        float(nxt["path_length"].reshape(-1)[0]), self.signature_fn(nxt).reshape(-1).cpu())


# ----------------------------------------------------------------------------------------------
# Evaluation and checkpoints
# ----------------------------------------------------------------------------------------------


class GreedyQ(TensorDictModuleBase):
    """The greedy action of ``qnet``: what :func:`make_actor`'s ``QValueActor`` writes
    (``action_value``, ``action`` = the first argmax, ``chosen_action_value``), without the
    TensorDict plumbing that costs more than the network itself on one robot (evaluation only)."""

    def __init__(self, qnet: QNetwork):
        super().__init__()
        self.qnet = qnet
        self.in_keys = ["observation"]
        self.out_keys = ["action", "action_value", "chosen_action_value"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        values = self.qnet(td.get("observation"))
        action = torch.argmax(values, dim=-1)
        td.update({"action": action, "action_value": values,
                   "chosen_action_value": values.gather(-1, action.unsqueeze(-1))})
        return td


class PolicyChain(TensorDictModuleBase):
    """Runs TensorDict modules one after the other on the same TensorDict: a
    ``TensorDictSequential`` without its per-call key selection (evaluation only)."""

    def __init__(self, *modules: TensorDictModuleBase):
        super().__init__()
        self.steps = nn.ModuleList(modules)
        self.in_keys = sorted({k for m in modules for k in m.in_keys})
        self.out_keys = list(dict.fromkeys(k for m in modules for k in m.out_keys))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for module in self.steps:
            td = module(td)
        return td


def _greedy_policy(cfg: Config, qnet: QNetwork, env, memory=None, seed: int = 0):
    """The evaluated policy: greedy Q, then the memory module (if enabled), then the loop breaker."""
    modules = [GreedyQ(qnet)]
    if cfg.memory.enabled and memory is not None:
        modules += [InitFlag(), make_memory_module(cfg, env.B, env.channel_names, memory)]
    if cfg.dqn.eval_epsilon > 0:
        names = list(env.channel_names)
        modules.append(StagnationEpsilon(env.B, cfg.dqn.eval_epsilon, cfg.memory.window,
                                         cfg.memory.repeat_limit, seed=seed, obstacle_channel=obstacle_channel(cfg),
                                         guide_channel=guide_channel(cfg),
                                         spare_channel=names.index("home_spare") if "home_spare" in names else None))
    return PolicyChain(*modules) if len(modules) > 1 else modules[0]


def _checkpoint_config(ckpt: dict, path: Path) -> Config:
    try:
        return from_dict(Config, ckpt["config"], str(path))
    except (KeyError, TypeError):
        raise InputError(path, "dqn checkpoint has no readable 'config'") from None


def policy_from_checkpoint(ckpt: dict, path: Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` for a ``kind: dqn`` checkpoint (used by ``eval.py``).

    ``env_kwargs`` are the observation settings the network was trained with (``obs_crop``,
    ``obs_scales``, ``obs_global``); ``make_policy(env)`` builds the greedy policy for any env built
    with them, on any map size (the Q-network input does not depend on the map).
    """
    path = Path(path)
    cfg = _checkpoint_config(ckpt, path)
    env_kwargs = ckpt.get("env_kwargs")
    if not isinstance(env_kwargs, dict) or "qnet" not in ckpt:
        raise InputError(path, "dqn checkpoint lacks 'env_kwargs' or 'qnet'")
    stored = env_kwargs
    env_kwargs = {"obs_crop": int(stored["obs_crop"]), "obs_scales": tuple(stored["obs_scales"]),
                  "obs_global": bool(stored["obs_global"]),
                  "obs_guide": bool(stored.get("obs_guide", False))}
    for key in ("dock", "obs_home", "obs_home_guide", "obs_home_closer"):  # a mission model's actions and channels
        if key in stored:
            env_kwargs[key] = bool(stored[key])
    if "home_spare_steps" in stored:
        env_kwargs["home_spare_steps"] = float(stored["home_spare_steps"])
    memory_state = ckpt.get("memory")

    def make_policy(env):
        if list(env.channel_names) != list(ckpt.get("channel_names", env.channel_names)):
            raise InputError(path, "the env's observation channels differ from the checkpoint's")
        # the action set the network was trained with (a 4-action model also runs in a dock env: it
        # never docks; the shield does that for it)
        qnet = qnet_from_checkpoint(cfg, ckpt, path, env.n_channels, env.channel_names).to(env.device)
        memory = None
        if cfg.memory.enabled and memory_state:
            from permqn.paper.memory import TrajectoryMemory

            memory = TrajectoryMemory(cfg.memory.capacity, cfg.memory.mu, cfg.memory.retrieve_k)
            memory.load_state_dict(memory_state)
        return _greedy_policy(cfg, qnet, env, memory, seed=int(ckpt.get("seed", 0)))

    return env_kwargs, make_policy


#: Weight of steps_ratio in the ``train.keep_best`` selection score ``coverage - w * steps_ratio``:
#: coverage dominates; among equal coverage, fewer steps win (ours).
BEST_STEPS_WEIGHT = 0.05


def selection_score(aggregate: dict) -> float:
    """The ``train.keep_best`` score of an evaluation: ``coverage - 0.05 * steps_ratio``, minus the
    stranded rate in mission evaluations (ours: a stranded episode costs as much as a whole map)."""
    cov, sr = aggregate.get("coverage"), aggregate.get("steps_ratio")
    if cov is None:
        return -math.inf
    score = float(cov) - BEST_STEPS_WEIGHT * (float(sr) if sr is not None else 3.0)
    if aggregate.get("stranded") is not None:
        score -= float(aggregate["stranded"])
    return score


def export_checkpoint(src: str | Path, dst: str | Path) -> dict:
    """Copy a training checkpoint without its training-only state (optimizer, loss/target
    parameters): what ``permqn/data/models/cnn-dqn.pt`` ships. Returns the exported dict."""
    ckpt = torch.load(Path(src), map_location="cpu", weights_only=True)
    slim = {k: v for k, v in ckpt.items() if k not in ("optimizer", "loss")}
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    checkpoint.save(slim, Path(dst))
    return slim


def _eval_sources(cfg: Config) -> tuple[list, list]:
    """(map files, [H, W, density, count] lists) of the periodic greedy evaluation."""
    return list(cfg.train.eval_maps), [list(x) for x in cfg.dqn.eval_random]


def evaluate(cfg: Config, qnet: QNetwork, memory, seed: int, plot: bool = False):
    """Greedy evaluation on the held-out generated maps (``dqn.eval_random``) and ``train.eval_maps``.

    Held-out: generated with seeds ``seed + 10_000 + i``, never used by the training env (which
    draws its maps from its own generator seeded with ``cfg.seed``).

    Returns:
        ``(result, figures)`` shaped like :func:`permqn.evaluation.episodes.evaluate_maps`'s, plus
        ``"recalls"``: the recalls the evaluation fired (they are not added to ``memory.recalls``,
        which counts training recalls for ``train/recalls``).
    """
    from permqn.evaluation.episodes import evaluate_maps
    from permqn.evaluation.metrics import combine

    kwargs = env_obs_kwargs(cfg)
    kwargs["obs_scales"] = tuple(kwargs["obs_scales"])
    make = lambda env: _greedy_policy(cfg, qnet, env, memory, seed=seed)  # noqa: E731
    was_training = qnet.training
    qnet.eval()
    recalls_before = memory.recalls if memory is not None else 0
    per_map, figures = [], {}
    files, randoms = _eval_sources(cfg)
    e = cfg.env
    budget = tuple(e.budget_factor) if isinstance(e.budget_factor, list) else e.budget_factor
    # (label, budget_factor, return_to_base, env options) of each evaluated mission
    missions = [("", budget, e.return_to_base, dict(recharge=e.recharge, charge_steps=e.charge_steps))]
    if cfg.dqn.eval_missions:
        missions = [(f"rtb{f:g}/" if n == 0 else f"recharge{f:g}/", float(f), True,
                     dict(recharge=int(n), charge_steps=e.charge_steps)) for f, n in cfg.dqn.eval_missions]
    plot_dir = Path(".") if plot else None
    for label, budget, rtb, options in missions:
        common = dict(episodes=cfg.train.eval_episodes, budget_factor=budget,
                      return_to_base=rtb, reward=cfg.reward, device=cfg.device,
                      env_kwargs=dict(kwargs, **options) if "dock" in kwargs else kwargs,
                      cell_size=e.cell_size, memory_limit_gb=e.memory_limit_gb)
        rows = []
        if files:
            res, figs = evaluate_maps(make, files, seed=seed, plot_dir=plot_dir, **common)
            rows += res["per_map"]
            figures.update(figs)
        for i, (h, w, density, count) in enumerate(randoms):
            res, figs = evaluate_maps(make, [], seed=seed + 10_000 + i,
                                      random_maps=(int(h), int(w), float(density), int(count)),
                                      plot_dir=plot_dir if not figures else None, **common)
            rows += res["per_map"]
            figures.update(figs)
        for row in rows:
            row["map"] = label + row["map"]
        per_map += rows
    qnet.train(was_training)
    eval_recalls = 0
    if memory is not None:
        eval_recalls, memory.recalls = memory.recalls - recalls_before, recalls_before
    return {"per_map": per_map, "aggregate": combine(per_map), "recalls": eval_recalls}, figures


def _figure_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return img


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


#: Seed offset between collector workers: worker ``w`` seeds its env with ``seed + w * stride``
#: (worker 0 uses the ``direct`` backend's seed).
WORKER_SEED_STRIDE = 1_000_003


def _worker_env(env_cfg, reward_cfg, seed: int, device, memory_key: str, memory_cfg, channel_names: list):
    """The env of one collector worker (``multi`` / ``ray``): the training env, plus the
    :class:`permqn.envs.collectors.EpisodeRecorder` that feeds the worker's trajectory memory."""
    from permqn.envs.collectors import EpisodeRecorder, with_recorder
    from permqn.envs.coverage import make_env
    from permqn.paper.memory import TrajectoryMemory

    # Built inside the worker process: seeding its global generator makes the worker's exploration
    # (EGreedyModule draws from it) reproducible, as the learner's own process is.
    torch.manual_seed(seed)
    env = make_env(env_cfg, reward_cfg, seed=seed, device=device)
    recorder = None
    if memory_cfg is not None:
        sig = _signature_fn(channel_names)
        recorder = EpisodeRecorder(
            memory_key, lambda: TrajectoryMemory(memory_cfg.capacity, memory_cfg.mu, memory_cfg.retrieve_k),
            lambda memory: _TrajectoryRecorder(env.B, memory, sig))
    return with_recorder(env, recorder)


def _epsilon_at(cfg: Config, frames: int) -> float:
    d = cfg.dqn
    frac = min(1.0, frames / max(1, d.eps_frames))
    return d.eps_start + (d.eps_end - d.eps_start) * frac


def learning_rate_at(lr: float, lr_end: Optional[float], frames: int, total: int) -> float:
    """``lr`` falling linearly to ``lr_end`` over ``total`` frames (constant when ``lr_end`` is None)."""
    if lr_end is None:
        return float(lr)
    return float(lr + (lr_end - lr) * min(1.0, frames / max(1, total)))


def train(cfg: Config, run_dir: Path, logger, resume: bool = False) -> dict:
    """Train the CNN Q-network (``mode: dqn``); writes ``checkpoint.pt`` and ``metrics.json``.

    Loop: a torchrl ``Collector`` steps the batched env (``env.batch_size`` robots, maps from
    ``env.map``: ``random`` = :class:`permqn.common.maps.RandomMaps` of mixed sizes and densities) with the
    policy QValueActor -> EGreedyModule -> MemoryRecallModule; each batch of
    ``dqn.frames_per_batch`` frames is written to the replay buffer (with its Eq 11 priority for the
    ``perm`` sampler), finished episodes go to the trajectory memory, and after
    ``dqn.warmup_frames`` frames ``dqn.updates_per_batch`` gradient steps follow each batch.
    Every ``train.eval_every`` frames a greedy evaluation runs (:func:`evaluate`), every
    ``train.checkpoint_every`` frames ``checkpoint.pt`` is written. ``resume`` restores the
    networks, optimizer, counters and memory from ``run_dir/checkpoint.pt``; the replay buffer is
    not checkpointed (it would be hundreds of MB) and refills during a new warm-up.

    Args:
        cfg: the run config (``mode: dqn``).
        run_dir: the run directory.
        logger: a :class:`permqn.common.logging.RunLogger`.
        resume: continue from ``run_dir/checkpoint.pt``.

    Returns:
        The final evaluation (``metrics.json``'s content).
    """
    from torchrl.modules import EGreedyModule

    from permqn.envs.collectors import WorkerMemoryRecall, as_rows, make_collector
    from permqn.envs.coverage import make_env

    run_dir = Path(run_dir)
    if cfg.dqn.threads > 0:
        torch.set_num_threads(cfg.dqn.threads)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device", "CUDA was asked for but is not available")
    torch.manual_seed(cfg.seed)
    if cfg.env.batch_size < 1:
        raise InputError("env.batch_size", "dqn training needs a batched env (env.batch_size >= 1)")
    if cfg.dqn.n_step < 1:
        raise InputError("dqn.n_step", f"must be >= 1, got {cfg.dqn.n_step}")
    if not cfg.dqn.replay_ratio >= 0:
        raise InputError("dqn.replay_ratio", f"must be >= 0, got {cfg.dqn.replay_ratio}")

    ckpt = None
    frames = updates = episodes = evals = 0
    best_score = -math.inf
    if resume:
        from permqn.common.checkpoint import read_checkpoint

        ckpt = read_checkpoint(run_dir / "checkpoint.pt")
        if ckpt["kind"] != "dqn" or "optimizer" not in ckpt:
            raise InputError(run_dir / "checkpoint.pt", "not a resumable dqn training checkpoint")
        frames, updates = int(ckpt["frames"]), int(ckpt["updates"])
        episodes, evals = int(ckpt["episodes"]), int(ckpt.get("evals", 0))
        best_score = float(ckpt.get("best_score", -math.inf))
        checkpoint.repair_json(run_dir / "best.pt", run_dir / "best.json")  # a kill between the two writes
        torch.manual_seed(cfg.seed + frames)

    env = make_env(cfg.env, cfg.reward, seed=cfg.seed + frames, device=device)
    learner = build_learner(cfg, env, device)
    if ckpt is None and cfg.dqn.init_from:
        init_from_checkpoint(learner.qnet, cfg.dqn.init_from, env.channel_names)
        learner.loss.target_value_network_params.update_(learner.loss.value_network_params)
    memory_module = make_memory_module(cfg, env.B, env.channel_names)
    memory = memory_module.memory
    if ckpt is not None:
        learner.qnet.load_state_dict(ckpt["qnet"])
        learner.loss.load_state_dict(ckpt["loss"])
        learner.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("memory"):
            memory.load_state_dict(ckpt["memory"])
    greedy = make_actor(learner.qnet, env)
    mask_ch, guide_ch = obstacle_channel(cfg), guide_action_channel(cfg)
    masked = mask_ch is not None or guide_ch is not None
    egreedy = EGreedyModule(env.full_action_spec_unbatched["action"], eps_init=cfg.dqn.eps_start,
                            eps_end=cfg.dqn.eps_end, annealing_num_steps=max(1, cfg.dqn.eps_frames),
                            action_mask_key="action_mask" if masked else None)
    egreedy = egreedy.to(device)
    egreedy.eps.fill_(_epsilon_at(cfg, frames))
    mask = ActionMask(mask_ch, env.missions.n_actions, base_channel(cfg), guide_ch, home_guide_action_channel(cfg))
    modules = ([mask] if masked else []) + [greedy, egreedy]
    backend, workers = cfg.collector.backend, cfg.collector.workers
    memory_key = f"dqn-{os.getpid()}-{id(memory)}"
    if cfg.memory.enabled:
        recall = memory_module if backend == "direct" else WorkerMemoryRecall(memory_module, memory_key)
        modules += [InitFlag(), recall]
    policy = TensorDictSequential(*modules)

    rb, rb_kind = make_replay_buffer(cfg.replay, seed=cfg.seed + frames)
    rows = env.B * workers  # robots of one collected batch, all workers together
    recorder = _TrajectoryRecorder(rows, memory, _signature_fn(env.channel_names)) if cfg.memory.enabled else None

    total = cfg.train.total_frames
    stop = min(total, cfg.train.stop_at) if cfg.train.stop_at > 0 else total
    fpb = cfg.dqn.frames_per_batch
    if fpb % rows:
        raise InputError("dqn.frames_per_batch", f"must be a multiple of env.batch_size x collector.workers ({rows}), got {fpb}")
    if backend == "direct":
        env_fns = env
    else:
        channels = list(env.channel_names)
        env_fns = [functools.partial(_worker_env, cfg.env, cfg.reward, cfg.seed + frames + WORKER_SEED_STRIDE * w,
                                     device, memory_key, cfg.memory if cfg.memory.enabled else None, channels)
                   for w in range(workers)]
    collector = make_collector(backend, env_fns, policy, frames_per_batch=fpb, device=device,
                               worker_cpus=cfg.collector.worker_cpus)

    bar = None
    if cfg.logging.progress:
        from tqdm import tqdm

        bar = tqdm(total=stop, initial=min(frames, stop), unit="frames", dynamic_ncols=True, mininterval=2.0)
    acc = {k: torch.zeros(rows) for k in REWARD_PARTS}
    t_start, frames_start = time.perf_counter(), frames
    next_eval = (frames // cfg.train.eval_every + 1) * cfg.train.eval_every if cfg.train.eval_every > 0 else math.inf
    ce = cfg.train.checkpoint_every
    next_ckpt = (frames // ce + 1) * ce if ce > 0 else math.inf
    loss_hist: list = []
    t_collect = t_update = 0.0
    update_debt = float(ckpt.get("update_debt", 0.0)) if ckpt is not None else 0.0
    updates_start = updates

    def save(final: bool = False, best: Optional[dict] = None) -> None:
        state = {
            "kind": "dqn", "version": 1, "config": to_dict(cfg), "seed": int(cfg.seed),
            "env_kwargs": env_obs_kwargs(cfg), "channel_names": list(env.channel_names),
            "in_channels": int(env.n_channels), "qnet": {k: v.cpu() for k, v in learner.qnet.state_dict().items()},
            "loss": {k: v.cpu() for k, v in learner.loss.state_dict().items()},
            "optimizer": learner.optimizer.state_dict(),
            "frames": int(frames), "updates": int(updates), "episodes": int(episodes), "evals": int(evals),
            "memory": memory.state_dict() if cfg.memory.enabled and len(memory) else {},
            "replay_sampler": rb_kind, "final": bool(final), "best_score": float(best_score),
            "update_debt": float(update_debt),
        }
        if best is not None:
            # Weights only (no optimizer / target network): a checkpoint for eval.py, not for --resume.
            state = {k: v for k, v in state.items() if k not in ("optimizer", "loss")}
            checkpoint.save_with_json(state, run_dir / "best.pt", run_dir / "best.json", best)
            return
        checkpoint.save(state, run_dir / "checkpoint.pt")

    it = iter(collector)
    tc = time.perf_counter()
    while frames < stop:
        data = as_rows(next(it))
        n = data.numel()
        frames += n
        egreedy.step(n)
        # ---- bookkeeping of finished episodes ----------------------------------------------
        nxt = data["next"]
        done = nxt["done"].reshape(data.shape)
        ep_rows = []
        for t in range(data.shape[1]):
            for k in REWARD_PARTS:
                acc[k] += nxt[k][:, t].reshape(-1).cpu()
            d = done[:, t].cpu()
            if d.any():
                for b in d.nonzero().reshape(-1).tolist():
                    last = nxt[b, t]
                    n_free = float(last["n_free"].reshape(-1)[0])
                    row = {"coverage": float(last["coverage"].reshape(-1)[0]),
                           "steps_ratio": float(last["step_count"].reshape(-1)[0]) / max(n_free - 1, 1.0),
                           "steps": float(last["step_count"].reshape(-1)[0]),
                           "n_free": n_free}
                    if "stranded" in last.keys():  # a mission episode
                        row.update(returned=float(last["at_base"].reshape(-1)[0]),
                                   stranded=float(last["stranded"].reshape(-1)[0]))
                    row.update({("episode_reward" if k == "reward" else k): float(acc[k][b]) for k in REWARD_PARTS})
                    ep_rows.append(row)
                    for k in REWARD_PARTS:
                        acc[k][b] = 0.0
        if recorder is not None:
            recorder.feed(data)
            if backend != "direct":  # recalls fired in the workers come back in the batch
                memory.recalls += int(data["recalled"].sum())
        rb.extend(_transitions(data.cpu(), cfg.replay, rb_kind, cfg.dqn.n_step, cfg.dqn.gamma))
        t_collect += time.perf_counter() - tc
        # ---- learning -------------------------------------------------------------------------
        tu = time.perf_counter()
        if frames >= cfg.dqn.warmup_frames and len(rb) >= cfg.replay.batch_size:
            lr = learning_rate_at(cfg.dqn.lr, cfg.dqn.lr_end, frames, total)
            for group in learner.optimizer.param_groups:
                group["lr"] = lr
            n_updates = updates_due(cfg.dqn, n, update_debt)
            update_debt += n * cfg.dqn.replay_ratio - n_updates if cfg.dqn.replay_ratio > 0 else 0.0
            for _ in range(n_updates):
                batch = rb.sample().to(device)
                out = learner_update(learner, batch)
                loss_hist.append(out["loss"])
                updates += 1
                if rb_kind == "td":
                    rb.update_tensordict_priority(batch)
                elif rb_kind == "td_fallback" or (rb_kind == "perm" and cfg.replay.td_error_mix > 0):
                    rb.update_priority(batch["index"], batch["td_error"].detach().reshape(-1).cpu())
        # the new weights and the annealed epsilon reach the workers before their next batch
        collector.update_policy_weights_()
        t_update += time.perf_counter() - tu
        # ---- logging ----------------------------------------------------------------------------
        for row in ep_rows:
            episodes += 1
            logger.scalars({f"train/{k}": v for k, v in row.items()}, frames)
        wall = time.perf_counter() - t_start
        logger.scalars({
            "train/loss": float(np.mean(loss_hist)) if loss_hist else None,
            "train/epsilon": float(egreedy.eps), "train/buffer_size": len(rb),
            "train/recalls": memory.recalls, "train/memory_size": len(memory), "train/episodes": episodes,
            "train/updates": updates, "train/lr": float(learner.optimizer.param_groups[0]["lr"]),
            "train/recall_rate": float(data["recalled"].float().mean()) if "recalled" in data.keys() else None,
            "time/env_steps_per_s": (frames - frames_start) / max(wall, 1e-9),
            "time/collect_s": t_collect, "time/update_s": t_update,
            "time/collect_ms_per_frame": 1e3 * t_collect / max(frames - frames_start, 1),
            "time/update_ms": 1e3 * t_update / max(updates - updates_start, 1) if updates > updates_start else None,
        }, frames)
        loss_hist = []
        if bar is not None:
            bar.update(min(n, max(0, stop - bar.n)))
            bar.set_postfix(eps=f"{float(egreedy.eps):.2f}", eps_done=episodes, refresh=False)
        if frames >= next_eval:
            next_eval += cfg.train.eval_every
            evals += 1
            want_img = cfg.logging.image_every > 0 and evals % cfg.logging.image_every == 1 % cfg.logging.image_every
            res, figs = evaluate(cfg, learner.qnet, memory if cfg.memory.enabled else None, cfg.seed, plot=want_img)
            agg = res["aggregate"]
            logger.scalars({f"eval/{k}": agg[k] for k in ("coverage", "steps_ratio", "success", "t90", "revisits", "bumps")}, frames)
            if cfg.train.keep_best and selection_score(agg) > best_score:
                best_score = selection_score(agg)
                save(best={"policy": str(run_dir / "best.pt"), "frames": int(frames), "score": best_score, **res})
            if figs:
                logger.image("eval/path", _figure_rgb(next(iter(figs.values()))), frames)
            for f in list(figs.values())[1:]:
                _figure_rgb(f)
        if frames >= next_ckpt:
            next_ckpt += ce
            save()
        tc = time.perf_counter()
    collector.shutdown()
    if bar is not None:
        bar.close()
    save(final=frames >= total)
    result, figs = evaluate(cfg, learner.qnet, memory if cfg.memory.enabled else None, cfg.seed)
    for f in figs.values():
        _figure_rgb(f)
    result = {"policy": str(run_dir / "checkpoint.pt"), "seed": int(cfg.seed), **result}
    logger.scalars({f"eval/final_{k}": result["aggregate"][k] for k in ("coverage", "steps_ratio", "success")}, frames)
    checkpoint.write_json(run_dir / "metrics.json", result)
    return result


def updates_due(dqn_cfg, frames: int, debt: float = 0.0) -> int:
    """Gradient updates after a batch of ``frames`` new frames: ``dqn.updates_per_batch``, or with
    ``dqn.replay_ratio > 0`` the whole part of ``debt + frames * replay_ratio`` (the fraction left
    over is the next batch's ``debt``), so the ratio holds whatever ``dqn.frames_per_batch`` is."""
    if dqn_cfg.replay_ratio > 0:
        return int(math.floor(debt + frames * dqn_cfg.replay_ratio + 1e-9))
    return int(dqn_cfg.updates_per_batch)



# ----------------------------------------------------------------------------------------------
# Learning curve
# ----------------------------------------------------------------------------------------------


def read_scalars(run_dir: str | Path) -> dict:
    """All scalars of a run's TensorBoard events: ``{tag: (steps, values)}`` (numpy arrays)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict = {}
    for events in sorted(Path(run_dir, "tensorboard").rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            ev = acc.Scalars(tag)
            steps, vals = out.get(tag, (np.zeros(0), np.zeros(0)))
            out[tag] = (np.concatenate([steps, [e.step for e in ev]]), np.concatenate([vals, [e.value for e in ev]]))
    return out


def plot_learning_curve(run_dir: str | Path, out_png: str | Path) -> None:
    """Plot a run's learning curve (training episodes' coverage and steps_ratio, smoothed, the
    greedy evaluations and, with ``train.keep_best``, the kept one) from its TensorBoard events
    (and ``best.json``) to ``out_png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = read_scalars(run_dir)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=110)
    for ax, key in zip(axes[:2], ("coverage", "steps_ratio")):
        if f"train/{key}" in s:
            x, y = s[f"train/{key}"]
            order = np.argsort(x, kind="stable")
            x, y = x[order], y[order]
            k = max(1, len(y) // 20)
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x, y, ".", alpha=0.25, color="tab:blue", label="training episodes")
            ax.plot(x[k - 1:], smooth, color="tab:blue", label=f"running mean ({k})")
        if f"eval/{key}" in s:
            x, y = s[f"eval/{key}"]
            ax.plot(x, y, "o-", color="tab:red", label="greedy eval (held-out maps)")
        best = Path(run_dir, "best.json")
        if best.is_file():
            import json

            b = json.loads(best.read_text())
            if b["aggregate"].get(key) is not None:
                ax.plot([b["frames"]], [b["aggregate"][key]], "*", ms=14, color="gold", mec="k",
                        label="best.pt (keep_best)")
        ax.set_xlabel("env frames")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if "train/loss" in s:
        x, y = s["train/loss"]
        axes[2].semilogy(x, y, color="tab:green")
        axes[2].set_title("TD loss")
        axes[2].set_xlabel("env frames")
        axes[2].grid(alpha=0.3)
    fig.suptitle(f"DQN learning curve: {Path(run_dir).name}")
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)


def plot_eval_curves(runs: dict, out_png: str | Path, title: str = "held-out greedy evaluations") -> None:
    """Held-out ``eval/steps_ratio`` and ``eval/coverage`` over env frames of several runs
    (``{label: run_dir}``) in one figure, for comparing training recipes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=110)
    for label, run_dir in runs.items():
        s = read_scalars(run_dir)
        for ax, key in zip(axes, ("steps_ratio", "coverage")):
            if f"eval/{key}" in s:
                x, y = s[f"eval/{key}"]
                order = np.argsort(x, kind="stable")
                ax.plot(x[order], y[order], "o-", ms=3, label=label)
    for ax, key in zip(axes, ("steps_ratio (lower is better)", "coverage")):
        ax.set_xlabel("env frames")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
