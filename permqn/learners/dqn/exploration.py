"""Exploration of the DQN: epsilon-greedy during training, the stagnation loop breaker in evaluation.

:func:`make_exploration` builds torchrl's :class:`~torchrl.modules.EGreedyModule` (random actions
drawn among the unmasked ones) with its :class:`~permqn.learners.dqn.masks.ActionMask`;
:func:`epsilon_at` is its annealed epsilon after a number of frames. :class:`StagnationEpsilon` is an
optional loop breaker of the greedy policy (a random action with probability ``dqn.eval_epsilon``
while the robot stagnates).
"""

from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.config import Config
from permqn.learners.dqn.masks import (
    ActionMask, base_channel, blocked_moves, guide_action_channel, guide_moves_of, home_guide_action_channel,
    obstacle_channel,
)


def epsilon_at(cfg: Config, frames: int) -> float:
    d = cfg.dqn
    frac = min(1.0, frames / max(1, d.eps_frames))
    return d.eps_start + (d.eps_end - d.eps_start) * frac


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


def make_exploration(cfg: Config, env, frames: int, device) -> tuple[Optional[ActionMask], TensorDictModuleBase]:
    """``(mask, egreedy)``: the :class:`ActionMask` of the config's masks (``None`` when nothing is
    masked) and torchrl's :class:`~torchrl.modules.EGreedyModule`, annealed from ``dqn.eps_start`` to
    ``dqn.eps_end`` over ``dqn.eps_frames`` frames and set to its value after ``frames`` frames (a
    resumed run); with a mask its random actions are drawn among the unmasked ones."""
    from torchrl.modules import EGreedyModule

    mask_ch, guide_ch = obstacle_channel(cfg), guide_action_channel(cfg)
    masked = mask_ch is not None or guide_ch is not None
    egreedy = EGreedyModule(env.full_action_spec_unbatched["action"], eps_init=cfg.dqn.eps_start,
                            eps_end=cfg.dqn.eps_end, annealing_num_steps=max(1, cfg.dqn.eps_frames),
                            action_mask_key="action_mask" if masked else None)
    egreedy = egreedy.to(device)
    egreedy.eps.fill_(epsilon_at(cfg, frames))
    mask = ActionMask(mask_ch, env.missions.n_actions, base_channel(cfg), guide_ch, home_guide_action_channel(cfg))
    return (mask if masked else None), egreedy
