"""Episode metrics (docs/spec.md#metrics): one definition, used by eval.py and by training.

An episode's metrics are read off the TensorDict of its last step (the env keeps the running
counts), so every consumer computes them the same way.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Optional

import torch
from tensordict import TensorDictBase

#: Every per-episode metric, in the order tables print them.
METRICS = (
    "coverage", "steps", "path_length", "bumps", "revisits", "steps_ratio",
    "t90", "t99", "energy_used", "returned", "success",
)

#: Metrics of energy missions (docs/missions.md), present only when the episode had them:
#: ``stranded`` (0/1), ``charges`` (recharges started), ``coverage_per_charge`` (coverage per battery,
#: the first one included), and the shield's ``shielded`` (0/1: it took over at least once) and
#: ``shield_steps`` (steps it overrode), recorded when a :class:`permqn.planners.safety.SafeReturn` acts.
MISSION_METRICS = ("stranded", "charges", "coverage_per_charge", "shielded", "shield_steps")


def _item(td: TensorDictBase, key: str) -> float:
    return float(td.get(key).reshape(-1)[0])


def episode_metrics(final: TensorDictBase, return_to_base: bool = False) -> dict:
    """Metrics of one finished episode from its last step's (unbatched) TensorDict.

    Args:
        final: the ``"next"`` TensorDict of the episode's last step (batch size ``[]``).
        return_to_base: whether success also requires ending at the base.

    Returns:
        ``coverage`` (visited coverable cells / n_free), ``steps``, ``path_length``, ``bumps``,
        ``revisits``, ``steps_ratio`` (steps / (n_free - 1); 1.0 is the lower bound for covering
        every cell), ``t90``/``t99`` (steps to 90%/99% coverage, ``None`` if never reached),
        ``energy_used`` (fraction of the budget), ``returned`` (at the base at the end) and
        ``success`` (coverage >= 0.99 and, with ``return_to_base``, returned), plus ``n_free``;
        with a mission (the step has ``"stranded"``) also ``stranded``, ``charges`` and
        ``coverage_per_charge``. ``steps`` counts every step: trips home and charging included.
    """
    n_free = _item(final, "n_free")
    coverage = _item(final, "n_visited") / max(n_free, 1.0)
    steps = _item(final, "step_count")
    returned = bool(_item(final, "at_base"))
    t90, t99 = _item(final, "t90"), _item(final, "t99")
    out = {
        "coverage": coverage,
        "steps": steps,
        "path_length": _item(final, "path_length"),
        "bumps": _item(final, "bumps"),
        "revisits": _item(final, "revisits"),
        "steps_ratio": steps / max(n_free - 1.0, 1.0),
        "t90": None if t90 < 0 else t90,
        "t99": None if t99 < 0 else t99,
        "energy_used": _item(final, "energy_used"),
        "returned": float(returned),
        "success": float(coverage >= 0.99 and (returned or not return_to_base)),
        "n_free": n_free,
    }
    if "stranded" in final.keys():  # a mission episode (permqn.world.missions)
        from permqn.world.missions import coverage_per_charge

        charges = _item(final, "charges")
        out.update(stranded=float(bool(_item(final, "stranded"))), charges=charges,
                   coverage_per_charge=coverage_per_charge(coverage, charges))
    return out


def aggregate(episodes: Iterable[Mapping[str, Optional[float]]], keys: Optional[Iterable[str]] = None) -> dict:
    """Mean, std and count of each metric over episodes (or maps); ``None`` values are skipped.

    ``keys``: the metrics to aggregate (default :data:`METRICS` and :data:`MISSION_METRICS`; the team
    metrics pass theirs, :data:`permqn.evaluation.team_metrics.TEAM_METRICS`).

    Returns:
        ``{METRIC: mean, METRIC + "_std": std, METRIC + "_count": count}``; a metric that is
        ``None`` in every input (``t99`` never reached) has mean and std ``None``.
    """
    episodes = list(episodes)
    out: dict = {}
    keys = [k for k in (METRICS + MISSION_METRICS if keys is None else tuple(keys)) if any(k in e for e in episodes)]
    for key in keys:
        vals = [float(e[key]) for e in episodes if e.get(key) is not None]
        out[key] = sum(vals) / len(vals) if vals else None
        if vals:
            mean = out[key]
            out[f"{key}_std"] = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))
        else:
            out[f"{key}_std"] = None
        out[f"{key}_count"] = len(vals)
    return out


#: Per-map properties of the episodes' maps and bases, not of the policy: the simple lower bound on
#: the steps of any covering walk (:func:`permqn.planners.tour.steps_lower_bound`), in steps and as a
#: steps_ratio. Every eval.py row carries them, so a policy's steps_ratio reads against the bound.
BOUND_METRICS = ("steps_lower_bound", "steps_ratio_lower_bound")


def combine(per_map: Iterable[Mapping[str, Optional[float]]], keys: Optional[Iterable[str]] = None) -> dict:
    """The aggregate over maps of per-map rows holding ``METRIC``, ``METRIC_std``, ``METRIC_count``.

    ``METRIC`` is the mean over maps of the per-map means (maps where the metric is defined; "mean over
    maps", docs/spec.md#command-line), so every map weighs the same; ``METRIC_std`` is the standard
    deviation over all episodes of all maps (pooled from the per-map means, stds and counts) and
    ``METRIC_count`` the number of episodes where the metric is defined. ``keys``: the metrics
    (default :data:`METRICS`, and the mission and bound metrics the rows have).
    """
    rows = list(per_map)
    out: dict = {}
    if keys is None:
        keys = METRICS + tuple(k for k in MISSION_METRICS + BOUND_METRICS if any(k in r for r in rows))
    for key in keys:
        parts = [(float(r[key]), float(r.get(f"{key}_std") or 0.0), int(r.get(f"{key}_count", 1)))
                 for r in rows if key in r and r[key] is not None and r.get(f"{key}_count", 1) > 0]
        n = sum(c for _, _, c in parts)
        if not parts:
            out.update({key: None, f"{key}_std": None, f"{key}_count": 0})
            continue
        pooled = sum(c * m for m, _, c in parts) / n
        var = sum(c * (sd ** 2 + (m - pooled) ** 2) for m, sd, c in parts) / n
        out.update({key: sum(m for m, _, _ in parts) / len(parts), f"{key}_std": math.sqrt(var),
                    f"{key}_count": n})
    return out


def finished_mask(done: torch.Tensor, already: torch.Tensor) -> torch.Tensor:
    """Envs whose episode ends at this step for the first time (``done`` and not ``already``)."""
    return done.reshape(-1) & ~already
