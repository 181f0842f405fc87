"""The evaluated (greedy) DQN policy: greedy Q, the trajectory memory, the loop breaker.

:class:`GreedyQ` and :class:`PolicyChain` do what torchrl's ``QValueActor`` and
``TensorDictSequential`` do, without the per-call TensorDict plumbing that costs more than the
network itself on one robot.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from permqn.common.config import Config
from permqn.learners.dqn.exploration import StagnationEpsilon
from permqn.learners.dqn.masks import guide_channel, obstacle_channel
from permqn.learners.dqn.memory import InitFlag, make_memory_module
from permqn.learners.dqn.network import QNetwork


class GreedyQ(TensorDictModuleBase):
    """The greedy action of ``qnet``: what the ``QValueActor`` of
    :func:`~permqn.learners.dqn.network.make_actor` writes (``action_value``, ``action`` = the first
    argmax, ``chosen_action_value``), without the TensorDict plumbing that costs more than the network itself on one robot (evaluation only)."""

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


def greedy_policy(cfg: Config, qnet: QNetwork, env, memory=None, seed: int = 0):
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
