"""The CNN Q-network of neural PERM-QN and its factories.

:class:`QNetwork` maps the env's uint8 ``"observation"`` ``[C, L, L]`` (robot-centred crops at several
scales plus a pooled global view, see :mod:`permqn.envs.coverage`) to one value per action. The input
size depends on the view settings only, never on the map, so one network runs on 16x16 and on
256x256 maps. :func:`make_qnet` builds it from a config, :func:`make_actor` wraps it in torchrl's
``QValueActor``; :func:`qnet_from_checkpoint` and :func:`init_from_checkpoint` load stored weights.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from permqn.common.config import Config
from permqn.common.errors import InputError
from permqn.learners.dqn.masks import (
    MASK_PENALTY, base_channel, blocked_actions, env_n_actions, guide_action_channel, home_guide_action_channel,
    obstacle_channel, off_guide,
)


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
            so the network itself decides when to turn home (:func:`~permqn.learners.dqn.masks.off_guide`).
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


def make_actor(qnet: QNetwork, env) -> TensorDictModuleBase:
    """``qnet`` in a :class:`~torchrl.modules.QValueActor` (writes ``action_value`` and ``action``)."""
    from torchrl.modules import QValueActor

    return QValueActor(qnet, in_keys=["observation"], spec=env.full_action_spec_unbatched)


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
