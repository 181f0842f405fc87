"""The DQN's periodic greedy evaluation on held-out maps and the ``train.keep_best`` score."""

from __future__ import annotations

import math
from pathlib import Path

from permqn.common.config import Config
from permqn.learners.dqn.checkpoint import env_obs_kwargs
from permqn.learners.dqn.network import QNetwork
from permqn.learners.dqn.policy import greedy_policy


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
    make = lambda env: greedy_policy(cfg, qnet, env, memory, seed=seed)  # noqa: E731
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
