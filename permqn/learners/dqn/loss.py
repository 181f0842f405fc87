"""The DQN loss and one gradient step.

:func:`make_loss` is torchrl's :class:`~torchrl.objectives.DQNLoss` (double DQN optional) or
:class:`FusedDQNLoss` (the same loss with one online forward); :func:`build_learner` puts the
Q-network, its ``QValueActor``, the loss, the target-network updater
(:class:`~torchrl.objectives.SoftUpdate` or :class:`~torchrl.objectives.HardUpdate`) and Adam together;
:func:`learner_update` is one clipped gradient step. :func:`learning_rate_at` and :func:`updates_due`
schedule the learning rate and the updates per collected batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import distance_loss

from permqn.common.config import Config
from permqn.learners.dqn.network import QNetwork, make_actor, make_qnet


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
    (:func:`permqn.learners.dqn.buffer.n_step_transitions`) and the TD(0) estimator discounts the
    bootstrap by ``gamma ** k``.

    Args:
        cfg: the run config (``dqn`` group; ``replay.importance_weights`` only matters through the
            sampled ``priority_weight`` key, which DQNLoss uses when present).
        env: a :class:`~permqn.envs.coverage.CoverageEnv` (for the observation size and the action spec).
        device: where the networks live.
    """
    d = cfg.dqn
    qnet = make_qnet(cfg, env.n_channels, env.missions.n_actions, env.channel_names).to(device)
    actor = make_actor(qnet, env).to(device)
    loss = make_loss(cfg, actor)
    updater = make_target_updater(cfg, loss)
    optimizer = torch.optim.Adam(loss.parameters(), lr=d.lr)
    return Learner(qnet, actor, loss, optimizer, updater, float(d.grad_clip))


def make_loss(cfg: Config, actor: TensorDictModuleBase) -> DQNLoss:
    """The DQN loss of ``actor`` (a delayed target network, ``dqn.double_dqn``, ``dqn.loss``) with its
    TD(0) value estimator (``dqn.gamma``): :class:`FusedDQNLoss` with ``dqn.fused_forward`` and double
    DQN, else torchrl's :class:`~torchrl.objectives.DQNLoss`."""
    d = cfg.dqn
    loss_cls = FusedDQNLoss if (d.fused_forward and d.double_dqn) else DQNLoss
    loss = loss_cls(actor, loss_function=d.loss, delay_value=True, double_dqn=d.double_dqn)
    loss.make_value_estimator(gamma=d.gamma)
    return loss


def make_target_updater(cfg: Config, loss: DQNLoss):
    """The target-network update of ``dqn.target_update``: Polyak averaging with ``dqn.tau``
    (``soft``) or a copy every ``dqn.target_update_interval`` updates (``hard``)."""
    from torchrl.objectives import HardUpdate, SoftUpdate

    d = cfg.dqn
    if d.target_update == "soft":
        return SoftUpdate(loss, tau=d.tau)
    return HardUpdate(loss, value_network_update_interval=d.target_update_interval)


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


def learning_rate_at(lr: float, lr_end: Optional[float], frames: int, total: int) -> float:
    """``lr`` falling linearly to ``lr_end`` over ``total`` frames (constant when ``lr_end`` is None)."""
    if lr_end is None:
        return float(lr)
    return float(lr + (lr_end - lr) * min(1.0, frames / max(1, total)))


def updates_due(dqn_cfg, frames: int, debt: float = 0.0) -> int:
    """Gradient updates after a batch of ``frames`` new frames: ``dqn.updates_per_batch``, or with
    ``dqn.replay_ratio > 0`` the whole part of ``debt + frames * replay_ratio`` (the fraction left
    over is the next batch's ``debt``), so the ratio holds whatever ``dqn.frames_per_batch`` is."""
    if dqn_cfg.replay_ratio > 0:
        return int(math.floor(debt + frames * dqn_cfg.replay_ratio + 1e-9))
    return int(dqn_cfg.updates_per_batch)
