"""The trajectory memory (:mod:`permqn.paper.memory`, Eqs 15-16) in the DQN's policy and training.

:func:`make_memory_module` builds the recall module of the policy; :class:`InitFlag` marks the first
step of an episode for it; :class:`TrajectoryRecorder` turns collected batches into finished
trajectories for the memory; :func:`signature_fn` is the memory's query vector read off the
observation.
"""

from __future__ import annotations

import functools
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.config import Config


class InitFlag(TensorDictModuleBase):
    """Writes ``is_init`` (``step_count == 0``: the first step of an episode) for the memory module."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["step_count"], ["is_init"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set("is_init", td.get("step_count").reshape(td.batch_size) == 0)
        return td


def signature_fn(channel_names: list) -> Callable[[TensorDictBase], torch.Tensor]:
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
    return MemoryRecallModule(memory, detector, enabled=m.enabled, signature_fn=signature_fn(channel_names))


class TrajectoryRecorder:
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
