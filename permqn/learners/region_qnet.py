"""Q-learning over regions: a fully convolutional Q-network and its Double DQN (semi-MDP) training.

* :class:`RegionQNet` -- a small U-Net over the per-pixel image of :class:`permqn.envs.regions.RegionEnv`
  (no fully connected layer): a per-pixel value map, average- (or max-) pooled by the region side
  ``G`` into one Q-value per coarse cell. The same weights run on any map size whose padded sides
  are multiples of ``G``.
* :func:`masked_q` / :func:`greedy_regions` -- invalid targets get ``-inf``; the greedy choice.
* :func:`double_dqn_target` -- ``r + gamma**k * Q_target(s', argmax_a Q(s', a))`` over the valid
  targets of ``s'``, 0 after a terminal macro step (or when ``s'`` has no valid target).
* :func:`make_region_buffer` -- a torchrl ``TensorDictReplayBuffer`` with the paper's priority
  sampler (:class:`permqn.paper.replay.PERMPrioritySampler`, Eq 13, through
  :func:`permqn.paper.replay.make_perm_replay_buffer`). The Eq 11 priority of a macro transition is
  computed by :func:`macro_priority`: cells covered and path length after it, its step count, and as
  ``R_multi`` its own reward, which already sums the ``k`` per-step rewards it spans (the Eq 12 window
  at the level of decisions).
* :func:`train_regions` -- epsilon-greedy collection over generated maps, Double DQN updates,
  TensorBoard scalars (``train/``, ``eval/``), a checkpoint (``kind`` :data:`CHECKPOINT_KIND`);
  optionally warm-started from the nearest-region rule's demonstrations (DQfD:
  :func:`large_margin_loss` beside the TD loss).
* :class:`RegionPolicy`, :func:`evaluate_region_policy`, :func:`compare_on_maps` -- greedy episodes and
  their ``steps_ratio`` / ``coverage``, beside the classical planners on the same maps and bases.
* :class:`QRegionStepPolicy`, :func:`policy_from_checkpoint` -- the greedy agent as a per-step policy
  over a ``CoverageEnv`` (:mod:`permqn.planners.regions`): what ``eval.py`` runs for a checkpoint.

Every default here is ours (small, CPU-sized).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import nn

from permqn.common import checkpoint as ckpt_lib
from permqn.common.logging import RunLogger
from permqn.common.maps import RandomMaps
from permqn.envs.coverage import CoverageEnv
from permqn.envs.regions import DEFAULT_MARGIN, REGION_CHANNELS, RegionEnv
from permqn.evaluation.episodes import run_episodes
from permqn.paper.replay import make_perm_replay_buffer, perm_priority
from permqn.planners import make_baseline
from permqn.planners.regions import RegionStepPolicy

__all__ = ["RegionQNet", "masked_q", "greedy_regions", "double_dqn_target", "macro_priority", "make_region_buffer",
           "large_margin_loss",
           "RegionTrainConfig", "train_regions", "RegionPolicy", "NearestRegionPolicy", "evaluate_region_policy",
           "compare_on_maps", "load_region_net", "CHECKPOINT_KIND", "QRegionStepPolicy",
           "policy_from_checkpoint"]

#: The ``kind`` of a region checkpoint.
CHECKPOINT_KIND = "region-dqn"


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


def _block(c_in: int, c_out: int, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=dilation, dilation=dilation), nn.ReLU(),
                         nn.Conv2d(c_out, c_out, 3, padding=dilation, dilation=dilation), nn.ReLU())


class RegionQNet(nn.Module):
    """A fully convolutional Q-network: one Q-value per ``region x region`` block of the input.

    A three-level U-Net (full, 1/2 and 1/4 resolution, the last with dilated convolutions for a wide
    receptive field), a per-pixel 1x1 output, pooled by ``region``.

    Args:
        in_channels: input planes (default: :data:`permqn.envs.regions.REGION_CHANNELS`).
        width: channels at full resolution (2x and 2x at the coarser levels).
        region: the region side ``G``; inputs must have sides that are multiples of it.
        pool: ``"avg"`` or ``"max"`` pooling of the per-pixel values into a region's Q-value.
    """

    def __init__(self, in_channels: int = len(REGION_CHANNELS), width: int = 16, region: int = 8, pool: str = "avg"):
        super().__init__()
        if pool not in ("avg", "max"):
            raise ValueError(f"pool must be 'avg' or 'max', got {pool!r}")
        self.in_channels, self.width, self.region, self.pool = int(in_channels), int(width), int(region), pool
        w = self.width
        self.enc1 = _block(in_channels, w)
        self.enc2 = _block(w, 2 * w)
        self.enc3 = nn.Sequential(_block(2 * w, 2 * w, dilation=2), _block(2 * w, 2 * w, dilation=4))
        self.dec2 = _block(4 * w, 2 * w)
        self.dec1 = _block(3 * w, w)
        self.head = nn.Conv2d(w, 1, 1)

    def pixel_values(self, x: torch.Tensor) -> torch.Tensor:
        """The per-pixel value map ``[B, H, W]`` of an image ``[B, C, H, W]`` (uint8 0/1 or float)."""
        x = x.float()
        e1 = self.enc1(x)
        e2 = self.enc2(F.max_pool2d(e1, 2, ceil_mode=True))
        e3 = self.enc3(F.max_pool2d(e2, 2, ceil_mode=True))
        d2 = self.dec2(torch.cat([F.interpolate(e3, size=e2.shape[-2:], mode="nearest"), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="nearest"), e1], 1))
        return self.head(d1)[:, 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values ``[B, (H / G) * (W / G)]`` (regions row-major) of images ``[B, C, H, W]``."""
        H, W = x.shape[-2:]
        if H % self.region or W % self.region:
            raise ValueError(f"input {H}x{W} is not a multiple of the region side {self.region}")
        v = self.pixel_values(x)[:, None]
        pool = F.avg_pool2d if self.pool == "avg" else F.max_pool2d
        return pool(v, self.region).flatten(1)

    def config(self) -> dict:
        return {"in_channels": self.in_channels, "width": self.width, "region": self.region, "pool": self.pool}


def masked_q(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``q`` with invalid targets (``mask`` False) at ``-inf``."""
    return q.masked_fill(~mask.bool(), float("-inf"))


def greedy_regions(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The valid target of highest Q per row (ties: the lowest index); 0 where none is valid."""
    a = masked_q(q, mask).argmax(-1)
    return torch.where(mask.bool().any(-1), a, torch.zeros_like(a))


def double_dqn_target(reward: torch.Tensor, macro_steps: torch.Tensor, terminated: torch.Tensor,
                      next_q_online: torch.Tensor, next_q_target: torch.Tensor, next_mask: torch.Tensor,
                      gamma: float) -> torch.Tensor:
    """The semi-MDP Double DQN target ``r + gamma**k * Q_target(s', argmax_a Q_online(s', a))``.

    The argmax runs over the valid targets of ``s'``; the bootstrap is 0 after a terminal macro step
    and where ``s'`` has no valid target. Shapes: ``[N]`` (or ``[N, 1]``) for ``reward``, ``macro_steps``,
    ``terminated``; ``[N, R]`` for the Q-values and ``next_mask``. Returns float ``[N]``.
    """
    reward = reward.reshape(-1).float()
    k = macro_steps.reshape(-1).float()
    alive = ~terminated.reshape(-1).bool() & next_mask.bool().any(-1)
    a_star = greedy_regions(next_q_online, next_mask)
    boot = next_q_target.gather(1, a_star[:, None])[:, 0]
    return reward + torch.where(alive, (gamma ** k) * boot, torch.zeros_like(boot))


# ----------------------------------------------------------------------------------------------
# Replay
# ----------------------------------------------------------------------------------------------


def macro_priority(nxt: TensorDictBase, time_decay: float = 0.999, epsilon: float = 0.01) -> torch.Tensor:
    """Eq 11 of macro transitions ``[N]``: ``(n_visited / path_length + reward) * time_decay**step_count
    + epsilon``, read after the macro step (its reward is the Eq 12 window; module docstring)."""
    n = nxt.batch_size[0]
    return perm_priority(nxt["n_visited"].reshape(n).float(), nxt["path_length"].reshape(n).float(),
                         nxt["reward"].reshape(n).float(), nxt["step_count"].reshape(n).float(), time_decay,
                         epsilon).float()


def make_region_buffer(capacity: int, batch_size: int, seed: int = 0, sampler: str = "perm",
                       epsilon: float = 0.01):
    """The replay of macro transitions: ``"perm"`` (the paper's Eq 13 sampler and Algorithm 2's writer,
    the data carrying ``"priority"``) or ``"uniform"`` (a ring buffer)."""
    gen = torch.Generator().manual_seed(int(seed))
    if sampler == "perm":
        return make_perm_replay_buffer(capacity, batch_size, generator=gen, epsilon=epsilon)
    if sampler == "uniform":
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size, generator=gen)
    raise ValueError(f"sampler must be 'perm' or 'uniform', got {sampler!r}")


def transitions(td: TensorDictBase, time_decay: float, epsilon: float, demo: bool = False) -> TensorDictBase:
    """The flat macro transitions ``[B]`` of one ``env.step`` output (observation, mask, action and
    ``next``'s observation, mask, reward, k, terminated), with their Eq 11 ``priority`` and ``demo``
    (a demonstration's: the large-margin loss applies to it)."""
    nxt = td["next"]
    B = td.numel()
    flat = lambda t: t.reshape(B, *t.shape[len(td.batch_size):])  # noqa: E731
    out = TensorDict({
        "observation": flat(td["observation"]), "action_mask": flat(td["action_mask"]),
        "action": flat(td["action"]).reshape(B),
        "next": TensorDict({
            "observation": flat(nxt["observation"]), "action_mask": flat(nxt["action_mask"]),
            "reward": flat(nxt["reward"]).reshape(B), "macro_steps": flat(nxt["macro_steps"]).reshape(B),
            "terminated": flat(nxt["terminated"]).reshape(B),
        }, batch_size=[B]),
    }, batch_size=[B])
    out["priority"] = macro_priority(nxt.reshape(B), time_decay, epsilon)
    out["demo"] = torch.full((B,), bool(demo))
    return out


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


@dataclass
class RegionTrainConfig:
    """The settings of :func:`train_regions` (all ours; the defaults are a small CPU run).

    Maps are generated (:class:`permqn.common.maps.RandomMaps`) with ``map_size`` sides and densities
    drawn from ``density``; ``batch`` robots act side by side; ``macro_steps`` is the number of env
    steps of the batch (decisions per robot). Evaluation: ``eval_maps`` generated maps of the same
    kind from ``seed + 1000``, ``eval_episodes`` each.

    Warm start from demonstrations (DQfD; off with ``demo_macro_steps = 0``): before the agent acts,
    the nearest-region rule acts for ``demo_macro_steps`` env steps and its macro transitions enter
    the buffer flagged ``demo``; ``pretrain_updates`` updates on them alone follow; every update
    adds ``margin_weight`` times :func:`large_margin_loss` (margin ``margin``) over the demonstrations
    in its batch to the TD loss.
    """

    map_size: int = 24
    density: tuple = (0.1, 0.25)
    region: int = 8
    batch: int = 4
    macro_steps: int = 300
    gamma: float = 0.99
    lr: float = 5e-4
    width: int = 16
    pool: str = "avg"
    replay: str = "perm"
    capacity: int = 20000
    batch_size: int = 32
    warmup: int = 64
    updates_per_step: int = 2
    target_every: int = 50
    eps_start: float = 0.5
    eps_end: float = 0.05
    eps_steps: int = 200
    reward_scale: float = 0.1
    time_decay: float = 0.999
    priority_epsilon: float = 0.01
    grad_clip: float = 10.0
    eval_every: int = 100
    eval_maps: int = 2
    eval_episodes: int = 2
    seed: int = 0
    budget_factor: float = 3.0
    demo_macro_steps: int = 0
    pretrain_updates: int = 0
    margin: float = 0.8
    margin_weight: float = 1.0
    extra: dict = field(default_factory=dict)


def _epsilon(cfg: RegionTrainConfig, step: int) -> float:
    frac = min(1.0, step / max(cfg.eps_steps, 1))
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def _explore_actions(q: torch.Tensor, mask: torch.Tensor, eps: float, gen: torch.Generator) -> torch.Tensor:
    """Epsilon-greedy over the valid targets (uniform among them with probability ``eps``)."""
    greedy = greedy_regions(q, mask)
    weights = mask.float() + (~mask.any(-1, keepdim=True)).float()  # a row with no valid target: any
    rand = torch.multinomial(weights, 1, generator=gen)[:, 0]
    pick = torch.rand(q.shape[0], generator=gen) < eps
    return torch.where(pick, rand, greedy)


def large_margin_loss(q: torch.Tensor, mask: torch.Tensor, action: torch.Tensor, demo: torch.Tensor,
                      margin: float) -> torch.Tensor:
    """DQfD's supervised loss (Hester et al. 2018, Eq 2) over the demonstrations of a batch:
    ``max_a [Q(s, a) + margin * (a != a_E)] - Q(s, a_E)`` over the valid targets ``a``, averaged over
    the rows with ``demo`` (0 when there are none). It is 0 once the demonstrated target ``a_E``
    leads every other valid one by ``margin``."""
    if not bool(demo.any()):
        return q.new_zeros(())
    q, mask, action = q[demo], mask[demo].bool(), action[demo].reshape(-1)
    bonus = torch.full_like(q, float(margin)).scatter(1, action[:, None], 0.0)
    best = masked_q(q + bonus, mask).max(1).values
    return (best - q.gather(1, action[:, None])[:, 0]).mean()


def dqn_loss(net: RegionQNet, target_net: RegionQNet, batch: TensorDictBase, gamma: float,
             reward_scale: float = 1.0, margin: float = 0.8,
             margin_weight: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber loss of a sampled batch against :func:`double_dqn_target`, plus ``margin_weight`` times
    :func:`large_margin_loss` over its demonstrations (key ``demo``); returns ``(loss, td_error)``."""
    nxt = batch["next"]
    q_all = net(batch["observation"])
    q = q_all.gather(1, batch["action"].reshape(-1, 1))[:, 0]
    with torch.no_grad():
        next_obs = nxt["observation"]
        target = double_dqn_target(nxt["reward"] * reward_scale, nxt["macro_steps"], nxt["terminated"],
                                   net(next_obs), target_net(next_obs), nxt["action_mask"], gamma)
    loss = F.smooth_l1_loss(q, target)
    if margin_weight > 0 and "demo" in batch.keys():
        loss = loss + margin_weight * large_margin_loss(q_all, batch["action_mask"], batch["action"], batch["demo"],
                                                        margin)
    return loss, (target - q).detach()


def make_train_env(cfg: RegionTrainConfig) -> RegionEnv:
    maps = RandomMaps(cfg.map_size, cfg.map_size, tuple(cfg.density))
    base = CoverageEnv(maps, batch_size=(cfg.batch,), seed=cfg.seed, budget_factor=cfg.budget_factor)
    return RegionEnv(base, region=cfg.region)


def eval_grids(cfg: RegionTrainConfig) -> list[np.ndarray]:
    """The generated evaluation maps of a config (seeded by ``seed + 1000``; never trained on)."""
    maps = RandomMaps(cfg.map_size, cfg.map_size, tuple(cfg.density))
    grids = maps.sample(cfg.eval_maps, torch.Generator().manual_seed(cfg.seed + 1000))
    return [g.numpy() for g in grids]


def train_regions(cfg: RegionTrainConfig, run_dir: Optional[str | Path] = None, tensorboard: bool = True,
                  progress=None) -> dict:
    """Train a :class:`RegionQNet` by Double DQN over macro transitions (module docstring).

    Deterministic for one ``cfg.seed`` (the net, the maps, the bases, exploration and replay are
    seeded). Writes ``run_dir/checkpoint.pt`` (:func:`permqn.common.checkpoint.save`; loads with
    ``torch.load(weights_only=True)``) and TensorBoard events under ``run_dir/tensorboard`` when
    ``run_dir`` is given.

    Returns:
        ``{"net", "checkpoint", "history", "eval"}``: the trained network, the checkpoint dict, the
        logged training scalars per macro step, and the last evaluation's aggregate.
    """
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    env = make_train_env(cfg)
    net = RegionQNet(width=cfg.width, region=cfg.region, pool=cfg.pool)
    target_net = copy.deepcopy(net).requires_grad_(False)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rb = make_region_buffer(cfg.capacity, cfg.batch_size, seed=cfg.seed, sampler=cfg.replay,
                            epsilon=cfg.priority_epsilon)
    logger = RunLogger(Path(run_dir), "regions", enabled=tensorboard and run_dir is not None) if run_dir else None
    grids = eval_grids(cfg)
    history: list[dict] = []
    last_eval: dict = {}
    td = env.reset()
    updates, t0 = 0, time.time()
    margin_weight = cfg.margin_weight if cfg.demo_macro_steps > 0 else 0.0

    def update() -> float:
        nonlocal updates
        batch = rb.sample()
        loss, td_error = dqn_loss(net, target_net, batch, cfg.gamma, cfg.reward_scale, cfg.margin, margin_weight)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        if cfg.replay == "perm":
            rb.update_priority(batch["index"], td_error.abs())
        updates += 1
        if updates % cfg.target_every == 0:
            target_net.load_state_dict(net.state_dict())
        return float(loss.detach())

    rule = NearestRegionPolicy(env)
    for _ in range(cfg.demo_macro_steps):
        td["action"] = rule(td)["action"]
        td, root = env.step_and_maybe_reset(td)
        rb.extend(transitions(td, cfg.time_decay, cfg.priority_epsilon, demo=True))
        td = root
    for k in range(cfg.pretrain_updates if len(rb) else 0):
        loss = update()
        if logger is not None and (k + 1) % 50 == 0:
            logger.scalars({"train/pretrain_loss": loss}, k + 1)
    ep_reward = torch.zeros(cfg.batch)
    for step in range(1, cfg.macro_steps + 1):
        eps = _epsilon(cfg, step)
        with torch.no_grad():
            q = net(td["observation"])
        td["action"] = _explore_actions(q, td["action_mask"], eps, gen)
        td, root = env.step_and_maybe_reset(td)
        rb.extend(transitions(td, cfg.time_decay, cfg.priority_epsilon))
        nxt = td["next"]
        ep_reward += nxt["reward"].reshape(-1)
        row = {"train/epsilon": eps, "train/macro_reward": float(nxt["reward"].mean()),
               "train/macro_steps_k": float(nxt["macro_steps"].float().mean()), "train/buffer": len(rb)}
        ended = nxt["done"].reshape(-1)
        if bool(ended.any()):
            sr = nxt["step_count"].reshape(-1).float() / (nxt["n_free"].reshape(-1).float() - 1).clamp(min=1)
            row.update({"train/episode_steps_ratio": float(sr[ended].mean()),
                        "train/episode_coverage": float(nxt["coverage"].reshape(-1)[ended].mean()),
                        "train/episode_reward": float(ep_reward[ended].mean())})
            ep_reward[ended] = 0
        if len(rb) >= cfg.warmup:
            row["train/loss"] = float(np.mean([update() for _ in range(cfg.updates_per_step)]))
        if cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.macro_steps):
            last_eval = aggregate(evaluate_region_policy(net, grids, episodes=cfg.eval_episodes, seed=cfg.seed,
                                                         region=cfg.region, budget_factor=cfg.budget_factor))
            row.update({f"eval/{k}": v for k, v in last_eval.items()})
            if progress is not None:
                progress(f"macro step {step}: eval steps_ratio {last_eval['steps_ratio']:.3f} "
                         f"coverage {last_eval['coverage']:.3f} ({time.time() - t0:.0f} s)")
        row["time/seconds"] = time.time() - t0
        history.append(row)
        if logger is not None:
            logger.scalars(row, step)
        td = root
    ckpt = {"kind": CHECKPOINT_KIND, "model": {k: v.detach().clone() for k, v in net.state_dict().items()},
            "net": net.config(), "config": {k: (list(v) if isinstance(v, tuple) else v)
                                            for k, v in asdict(cfg).items()},
            "macro_steps": cfg.macro_steps, "eval": last_eval}
    if run_dir is not None:
        ckpt_lib.save(ckpt, Path(run_dir) / "checkpoint.pt")
    if logger is not None:
        logger.close()
    return {"net": net, "checkpoint": ckpt, "history": history, "eval": last_eval}


def load_region_net(path_or_ckpt: Any) -> RegionQNet:
    """The :class:`RegionQNet` of a checkpoint file or dict (``kind`` :data:`CHECKPOINT_KIND`)."""
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else ckpt_lib.load(path_or_ckpt)
    if ckpt.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"not a region checkpoint (kind {ckpt.get('kind')!r})")
    net = RegionQNet(**ckpt["net"])
    net.load_state_dict(ckpt["model"])
    return net.eval()


# ----------------------------------------------------------------------------------------------
# Greedy policy and evaluation
# ----------------------------------------------------------------------------------------------


class RegionPolicy(nn.Module):
    """The greedy region policy of a :class:`RegionQNet`: writes ``"action"`` (the valid target of
    highest Q) into a :class:`permqn.envs.regions.RegionEnv` step's TensorDict."""

    def __init__(self, net: RegionQNet):
        super().__init__()
        self.net = net

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs, mask = td["observation"], td["action_mask"]
        lead = mask.shape[:-1]
        q = self.net(obs.reshape(-1, *obs.shape[-3:]))
        td["action"] = greedy_regions(q, mask.reshape(-1, mask.shape[-1])).reshape(lead)
        return td


class NearestRegionPolicy(nn.Module):
    """The region of the nearest open cell (:meth:`permqn.envs.regions.RegionEnv.nearest_regions`): the
    nearest-frontier rule at the level of regions, with the region finished before the next choice.
    A reference for what the Q-network's choices add."""

    def __init__(self, env: RegionEnv):
        super().__init__()
        self.env = env

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td["action"] = self.env.nearest_regions().reshape(self.env.batch_size)
        return td


class QRegionStepPolicy(RegionStepPolicy):
    """The greedy region agent of a :class:`RegionQNet` as a per-step policy over a ``CoverageEnv``
    (:class:`permqn.planners.regions.RegionStepPolicy`): at each decision it builds the region
    observation of the deciding robots and takes the valid target of highest Q. What ``eval.py`` runs
    for a ``kind: region-dqn`` checkpoint."""

    def __init__(self, net: RegionQNet, env: Any, **kwargs):
        super().__init__(env, region=net.region, **kwargs)
        self.net = net.eval()

    @torch.no_grad()
    def decide(self, robots, codes, pos, base, open_cells, mask) -> list[int]:
        idx = torch.tensor(robots, dtype=torch.long)
        obs = self.observation(codes[idx], pos[idx], base[idx], open_cells[robots])
        q = self.net(obs)
        return greedy_regions(q, torch.from_numpy(mask[robots])).tolist()


def policy_from_checkpoint(ckpt: dict, path: Path) -> tuple[dict, Any]:
    """``(env_kwargs, make_policy)`` for a ``kind: region-dqn`` checkpoint (used by ``eval.py``): the
    policy reads the world, so the env renders a minimal observation."""
    from permqn.common.errors import InputError

    try:
        net = load_region_net(ckpt)
    except (KeyError, TypeError, RuntimeError) as e:
        raise InputError(path, f"region checkpoint is malformed ({e})") from None
    env_kwargs = dict(obs_crop=3, obs_scales=(1,), obs_global=False)
    return env_kwargs, lambda env: QRegionStepPolicy(net, env)


def _episode_env(grid: np.ndarray, episodes: int, seed: int, budget_factor: float, **kwargs) -> CoverageEnv:
    return CoverageEnv(torch.as_tensor(grid), batch_size=(episodes,), seed=seed, budget_factor=budget_factor, **kwargs)


def evaluate_region_policy(net_or_policy: Any, grids: Sequence[np.ndarray], *, episodes: int = 3, seed: int = 0,
                           region: Optional[int] = None, budget_factor: float = 3.0,
                           margin: Optional[int] = DEFAULT_MARGIN) -> list[dict]:
    """Whole greedy episodes of the region agent (a :class:`RegionQNet`, a :class:`RegionPolicy`, or
    ``"nearest-region"`` for :class:`NearestRegionPolicy`, which needs ``region``) on each map (map
    ``i`` seeded ``seed + i``, its ``episodes`` bases drawn by the env as for every policy); one dict
    per episode with ``map``, ``base``, ``steps``, ``steps_ratio`` (``steps / (n_free - 1)``),
    ``coverage`` and ``decisions``. ``margin``: the explorer's (:class:`permqn.envs.regions.RegionExplorer`)."""
    nearest = net_or_policy == "nearest-region"
    if nearest:
        if region is None:
            raise ValueError("the nearest-region policy needs the region side")
        net = None
    else:
        policy = net_or_policy if isinstance(net_or_policy, RegionPolicy) else RegionPolicy(net_or_policy)
        net = policy.net
        region = region or net.region
    rows = []
    was_training = net.training if net is not None else False
    if net is not None:
        net.eval()
    for i, grid in enumerate(grids):
        env = RegionEnv(_episode_env(grid, episodes, seed + i, budget_factor), region=region, margin=margin)
        if nearest:
            policy = NearestRegionPolicy(env)
        td = env.reset()
        base = env.base.base.tolist()
        finals: list = [None] * episodes
        decisions = torch.zeros(episodes, dtype=torch.long)
        while any(f is None for f in finals):
            nxt = env.step(policy(td))["next"]
            decisions += torch.tensor([f is None for f in finals])
            for b in range(episodes):
                if finals[b] is None and bool(nxt["done"][b]):
                    steps, n_free = int(nxt["step_count"][b]), int(nxt["n_free"][b])
                    finals[b] = {"map": i, "base": base[b], "steps": steps,
                                 "steps_ratio": steps / max(n_free - 1, 1), "coverage": float(nxt["coverage"][b]),
                                 "decisions": int(decisions[b])}
            td = nxt
        rows += finals
    if net is not None:
        net.train(was_training)
    return rows


def evaluate_baseline(name: str, grids: Sequence[np.ndarray], *, episodes: int = 3, seed: int = 0,
                      budget_factor: float = 3.0) -> list[dict]:
    """The same episodes (maps, seeds, bases) as :func:`evaluate_region_policy` for a classical
    planner (:func:`permqn.planners.make_baseline`)."""
    rows = []
    for i, grid in enumerate(grids):
        env = _episode_env(grid, episodes, seed + i, budget_factor, include_known_map=True)
        finals, _ = run_episodes(env, make_baseline(name, env))
        base = env.base.tolist()
        rows += [{"map": i, "base": base[b], "steps": int(f["steps"]), "steps_ratio": float(f["steps_ratio"]),
                  "coverage": float(f["coverage"])} for b, f in enumerate(finals)]
    return rows


def aggregate(rows: Sequence[dict]) -> dict:
    """Mean ``steps_ratio`` and ``coverage`` of evaluation rows."""
    return {"steps_ratio": float(np.mean([r["steps_ratio"] for r in rows])),
            "coverage": float(np.mean([r["coverage"] for r in rows]))}


def compare_on_maps(net: Optional[RegionQNet], grids: Sequence[np.ndarray], *, episodes: int = 3, seed: int = 0,
                    baselines: Sequence[str] = ("frontier", "warnsdorff"), budget_factor: float = 3.0,
                    region: Optional[int] = None, margin: Optional[int] = DEFAULT_MARGIN) -> dict:
    """Mean ``steps_ratio`` and ``coverage`` of the region agent (left out when ``net`` is ``None``; then
    ``region`` is needed), :class:`NearestRegionPolicy` and the ``baselines`` on the same maps and bases:
    ``{policy: {"steps_ratio", "coverage", "per_map"}}`` (raises if a policy ran from other bases)."""
    out = {}
    region = region or net.region
    kw = dict(episodes=episodes, seed=seed, budget_factor=budget_factor)
    runs = []
    if net is not None:
        runs.append(("regions", evaluate_region_policy(net, grids, margin=margin, **kw)))
    runs.append(("nearest-region", evaluate_region_policy("nearest-region", grids, region=region, margin=margin, **kw)))
    runs += [(b, evaluate_baseline(b, grids, **kw)) for b in baselines]
    first = runs[0][1]
    for name, rows in runs:
        if [r["base"] for r in rows] != [r["base"] for r in first]:
            raise RuntimeError(f"{name} ran from other bases than {runs[0][0]}")
        per_map = [float(np.mean([r["steps_ratio"] for r in rows if r["map"] == i])) for i in range(len(grids))]
        out[name] = {**aggregate(rows), "per_map": per_map}
    return out
