"""Classical planners with the policy interface of the learned agents: the baselines
(:mod:`~permqn.planners.classical`: random, frontier, warnsdorff, boustrophedon), the known-map
reference (:mod:`~permqn.planners.reference`) and the safe-return shield
(:mod:`~permqn.planners.safety`). :func:`make_baseline` builds any of them by name. The team baselines
(several robots on one map) are :mod:`permqn.planners.team` (:func:`permqn.planners.team.make_team_policy`)."""

from __future__ import annotations

from typing import Any

from tensordict.nn import TensorDictModuleBase

from permqn.planners.classical import BASELINES, BoustrophedonPolicy, FrontierPolicy, RandomPolicy, WarnsdorffPolicy
from permqn.planners.reference import KnownMapGreedyPolicy, KnownMapPolicy
from permqn.planners.safety import SafeReturn

__all__ = ["BASELINES", "BoustrophedonPolicy", "FrontierPolicy", "KnownMapGreedyPolicy", "KnownMapPolicy",
           "RandomPolicy", "SafeReturn", "WarnsdorffPolicy", "make_baseline"]


def make_baseline(name: str, env: Any = None, seed: int = 0) -> TensorDictModuleBase:
    """Build a baseline by name (``random``, ``frontier``, ``warnsdorff``, ``boustrophedon``, or ``known-map``, the
    privileged reference of :mod:`permqn.planners.reference`: the known-map tour; ``known-map-greedy``
    is that module's nearest-unvisited walk; ``nearest-region`` is :mod:`permqn.planners.regions`' rule).

    Args:
        name: the baseline.
        env: the env it will act in (built with ``include_known_map=True`` for the planners).
        seed: seed of the random policy (the planners are deterministic).
    """
    if name == "random":
        return RandomPolicy(env, seed=seed)
    if name == "frontier":
        return FrontierPolicy(env)
    if name == "warnsdorff":
        return WarnsdorffPolicy(env)
    if name == "boustrophedon":
        return BoustrophedonPolicy(env)
    if name == "known-map":  # the privileged reference (it reads env.true_map): permqn.planners.reference
        return KnownMapPolicy(env)
    if name == "nearest-region":  # region decisions by the nearest open cell: permqn.planners.regions
        from permqn.planners.regions import NearestRegionStepPolicy

        return NearestRegionStepPolicy(env)
    if name == "known-map-greedy":  # privileged too: the nearest-unvisited walk on the true map
        return KnownMapGreedyPolicy(env)
    raise ValueError(f"unknown baseline {name!r}; expected one of {', '.join(BASELINES)}")
