"""Region choices by rollouts: the privileged one-step lookahead over the nearest-region rule, and
what a region Q-network can learn of it.

* :class:`RolloutRegionStepPolicy` -- at each decision, every valid region is tried by
  :func:`permqn.learners.rollout.region_rollout_costs` (the macro step on that region, then
  Warnsdorff's rule to the end, simulated on the robot's *true* map) and the cheapest is taken
  (ties: the nearest region). The simulation walks exactly what the explorer and the nearest-region
  rule then walk, so this policy never needs more steps than warnsdorff (Bertsekas' cost improvement
  of a rollout over a sequentially consistent base policy; a test checks it). It reads the true map:
  a reference of how much a region choice can gain, not an agent. With ``record`` it stores every
  decision with two or more valid regions (the observation, the mask, each valid region's rollout
  cost, the nearest region), and with ``epsilon`` it takes a random valid region that often (so the
  stored states are not only those of its own choices).
* :func:`cost_dataset`, :func:`fit_region_costs`, :func:`decision_gain` -- the rollout costs as a
  regression target of a :class:`permqn.learners.region_qnet.RegionQNet` (its Q-value of region
  ``a``: the cost of ``a`` minus the nearest region's, in tens of steps), and the steps a greedy
  choice on the fitted values gains over the nearest region on held-out decisions (the oracle's
  gain beside it). The network's input is the region observation plus a distance channel
  (``exp(-d / 16)`` of the known shortest path length from the robot).

Every default here is ours.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import torch

from permqn.learners.rollout import region_rollout_costs
from permqn.planners.regions import RegionStepPolicy
from permqn.world.cells import FREE, OBSTACLE, UNKNOWN, VISITED
from permqn.world.search import distance_field

__all__ = ["RolloutRegionStepPolicy", "cost_dataset", "fit_region_costs", "decision_gain", "DISTANCE_SCALE"]

#: The distance channel is ``exp(-d / DISTANCE_SCALE)``.
DISTANCE_SCALE = 16.0


class RolloutRegionStepPolicy(RegionStepPolicy):
    """The privileged rollout choice of region (module docstring) as a per-step policy.

    Args:
        env: the :class:`permqn.envs.coverage.CoverageEnv` it acts in (CPU).
        region: the region side ``G``.
        record: store the decisions in :attr:`records`.
        epsilon: probability of a uniformly random valid region instead of the cheapest.
        seed: the seed of those random choices.
        follow_nearest: act by the nearest-region rule (the rollouts only label): the decisions
            then come from warnsdorff's own episodes, the states a one-step improvement over it sees.
    """

    def __init__(self, env: Any, region: int = 8, record: bool = False, epsilon: float = 0.0, seed: int = 0,
                 follow_nearest: bool = False, **kwargs):
        super().__init__(env, region=region, **kwargs)
        self.record, self.epsilon, self.follow_nearest = bool(record), float(epsilon), bool(follow_nearest)
        self.rng = np.random.default_rng(seed)
        self.records: list[dict] = []

    def decide(self, robots, codes, pos, base, open_cells, mask) -> list[int]:
        w = self.env.world
        out = []
        for b in robots:
            cand = np.nonzero(mask[b])[0]
            if len(cand) == 0:
                out.append(-1)
                continue
            near = self.explorer.nearest_region(codes[b].numpy(), pos[b].tolist())
            bounds = np.array([self.explorer.bounds(int(t)) for t in cand])
            cost = region_rollout_costs(w, [b] * len(cand), bounds, self.step_cap)
            if self.record and len(cand) >= 2:
                obs = self.observation(codes[b:b + 1], pos[b:b + 1], base[b:b + 1], open_cells[b:b + 1])[0]
                self.records.append({"observation": obs, "mask": torch.from_numpy(mask[b].copy()),
                                     "regions": torch.from_numpy(cand), "cost": torch.from_numpy(cost),
                                     "nearest": int(near)})
            if self.epsilon > 0 and self.rng.random() < self.epsilon:
                out.append(int(self.rng.choice(cand)))
                continue
            cheapest = [int(t) for t, c in zip(cand, cost) if c == cost.min()]
            out.append(near if self.follow_nearest or near in cheapest else cheapest[0])
        return out


def _with_distance(obs: torch.Tensor) -> torch.Tensor:
    """Region observations ``[N, C, Hp, Wp]`` (uint8) plus the distance channel, as float."""
    free, obstacle, visited, robot = obs[:, 0].bool(), obs[:, 1].bool(), obs[:, 2].bool(), obs[:, 4].bool()
    codes = torch.full(free.shape, UNKNOWN, dtype=torch.int8)
    codes[free], codes[obstacle], codes[visited] = FREE, OBSTACLE, VISITED
    pos = robot.flatten(1).float().argmax(1)
    W = obs.shape[-1]
    dist = distance_field(codes != OBSTACLE, torch.stack([pos // W, pos % W], 1))
    near = torch.where(dist >= 0, torch.exp(-dist.float() / DISTANCE_SCALE), torch.zeros(()))
    return torch.cat([obs.float(), near[:, None]], 1)


def cost_dataset(records: Sequence[dict]) -> dict:
    """``{"x", "y", "mask", "nearest"}`` of decision records: the inputs (observation and distance
    channel), the targets ``(cost(a) - cost(nearest)) / 10`` per region (0 where invalid), the valid
    regions and the nearest region's index."""
    obs = torch.stack([r["observation"] for r in records])
    xs = torch.cat([_with_distance(obs[k:k + 512]) for k in range(0, len(obs), 512)])
    R = records[0]["mask"].shape[0]
    y = torch.zeros(len(records), R)
    m = torch.zeros(len(records), R, dtype=torch.bool)
    nearest = torch.tensor([r["nearest"] for r in records])
    for i, r in enumerate(records):
        c = r["cost"].float()
        near = c[(r["regions"] == r["nearest"]).nonzero()[0, 0]]
        y[i, r["regions"]] = (c - near) / 10.0
        m[i, r["regions"]] = True
    return {"x": xs, "y": y, "mask": m, "nearest": nearest}


def fit_region_costs(net: torch.nn.Module, data: dict, *, epochs: int = 3, lr: float = 1e-3, batch: int = 64,
                     seed: int = 0, progress=None) -> torch.nn.Module:
    """Least squares of ``net``'s per-region values against the rollout cost targets (valid regions)."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    x, y, m = data["x"], data["y"], data["mask"]
    for epoch in range(epochs):
        perm = torch.randperm(len(x), generator=gen)
        for k in range(0, len(x), batch):
            idx = perm[k:k + batch]
            loss = (((net(x[idx]) - y[idx]) ** 2) * m[idx]).sum() / m[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if progress is not None:
            progress(epoch, net)
    return net


@torch.no_grad()
def decision_gain(net: Optional[torch.nn.Module], data: dict, margins: Sequence[float] = (0, 1, 2, 4, 8)) -> dict:
    """On held-out decisions: the least-squares loss of ``net`` and of the zero predictor (every region
    as good as the nearest), and per margin the mean steps gained over the nearest region by taking
    the region of lowest fitted cost where it beats the nearest's by more than ``margin`` steps (and
    how often that happens); ``oracle``: the mean gain of the cheapest rollout."""
    y, m, near = data["y"], data["mask"], data["nearest"]
    out = {"zero_loss": float(((y ** 2) * m).sum() / m.sum()),
           "oracle_gain": float(-(y.masked_fill(~m, float("inf")).min(1).values * 10).mean())}
    if net is None:
        return out
    p = torch.cat([net(data["x"][k:k + 256]) for k in range(0, len(y), 256)])
    out["loss"] = float((((p - y) ** 2) * m).sum() / m.sum())
    rel = (p - p.gather(1, near[:, None])).masked_fill(~m, float("inf"))
    best, value = rel.argmin(1), rel.min(1).values
    for margin in margins:
        use = -value > margin / 10.0
        pick = torch.where(use, best, near)
        out[f"gain_margin_{margin:g}"] = float(-(y.gather(1, pick[:, None])[:, 0] * 10).mean())
        out[f"deviates_margin_{margin:g}"] = float(use.float().mean())
    return out
