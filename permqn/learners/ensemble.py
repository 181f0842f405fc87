"""An ensemble of Q-networks trained alike: one policy from the mean of their outputs.

Networks trained with the same recipe and different seeds make different rare mistakes: a student
of DAgger that, in one state out of thousands, leaves its way home at the point of no return is
outvoted there by the others. :class:`QEnsemble` averages the members' outputs (the Q-values of DQN
members, the logits of DAgger students); the greedy action is the argmax of the mean. Every
member sees the same observation and applies its own action masks (a masked action carries
``MASK_PENALTY`` in every member, so it stays masked in the mean).

An ensemble checkpoint (:func:`ensemble_checkpoint`, ``scripts/ensemble_models.py``) is the first
member's checkpoint without its training state (:data:`TRAINING_KEYS`), with ``"ensemble"`` (the member count), ``"members"`` (their source files and
seeds) and the :class:`QEnsemble` state dict as ``"qnet"``; it loads like any ``kind: dqn``
checkpoint in eval.py (:func:`permqn.learners.dqn.policy_from_checkpoint`). It evaluates; it cannot
be trained on (resume, ``dqn.init_from``). Ours (docs/missions.md, "The guided mission model").
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from permqn.common.errors import InputError

__all__ = ["QEnsemble", "ensemble_checkpoint", "MATCHING_KEYS", "TRAINING_KEYS"]

#: Keys of a member's checkpoint that describe its training, not the network: an ensemble holds
#: none of them (it is not trained on; its memory would be one member's).
TRAINING_KEYS = ("optimizer", "loss", "memory", "frames", "updates", "episodes", "evals", "imitation", "json")

#: What the members of an ensemble must share: the kind, the env and observation settings and the
#: channel order (the network reads the same observation), and the network's shape (config).
MATCHING_KEYS = ("kind", "env_kwargs", "channel_names", "in_channels")


class QEnsemble(nn.Module):
    """``K`` networks of one architecture; ``forward`` is the mean of their outputs.

    Args:
        members: the networks (at least one); each maps an observation to ``[*, n_actions]``.
    """

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        if not members:
            raise ValueError("QEnsemble needs at least one member")
        self.members = nn.ModuleList(members)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        out = self.members[0](observation)
        for m in self.members[1:]:
            out = out + m(observation)
        return out / len(self.members)


def _config_without_seed(ckpt: dict, path) -> dict:
    """The checkpoint's config with the defaults of today's options filled in (a checkpoint saved
    before an option existed holds no key for it), less its seed and name."""
    from permqn.common.config import Config, from_dict, to_dict

    cfg = to_dict(from_dict(Config, dict(ckpt.get("config", {})), str(path)))
    cfg.pop("seed", None)
    cfg.pop("name", None)
    return cfg


def ensemble_checkpoint(paths: Sequence[str | Path]) -> dict:
    """The checkpoint of the ensemble of the ``kind: dqn`` checkpoints ``paths`` (two or more).

    Raises:
        InputError: a file that is not a single-network dqn checkpoint, or one whose observation,
            channels or config (the seed aside) differ from the first one's.
    """
    from permqn.common.checkpoint import read_checkpoint

    if len(paths) < 2:
        raise InputError("checkpoints", f"an ensemble needs at least two checkpoints, got {len(paths)}")
    if len({Path(p).resolve() for p in paths}) < len(paths):
        raise InputError("checkpoints", "a checkpoint is listed twice: the members must be different networks")
    ckpts = [read_checkpoint(p) for p in paths]
    first = ckpts[0]
    for p, c in zip(paths, ckpts):
        if c.get("kind") != "dqn" or "qnet" not in c:
            raise InputError(p, "not a dqn checkpoint (an ensemble is made of Q-networks)")
        if c.get("ensemble"):
            raise InputError(p, "is an ensemble already; list its members instead")
        for key in MATCHING_KEYS:
            if c.get(key) != first.get(key):
                raise InputError(p, f"its {key} differ from those of {paths[0]}: the members must see the same observation")
        if _config_without_seed(c, p) != _config_without_seed(first, paths[0]):
            raise InputError(p, f"its config differs from that of {paths[0]} (beyond the seed)")
    state = {}
    for i, c in enumerate(ckpts):
        state.update({f"members.{i}.{k}": v for k, v in c["qnet"].items()})
    out = {k: v for k, v in first.items() if k not in TRAINING_KEYS}
    out.update(qnet=state, ensemble=len(ckpts), memory={},
               members=[{"file": Path(p).name, "seed": int(c.get("seed", 0))} for p, c in zip(paths, ckpts)])
    return out
