"""Greedy evaluation of any policy on maps: the engine behind ``eval.py`` and ``metrics.json``.

Episodes of one map run side by side as the batch of one :class:`~permqn.envs.CoverageEnv`
(``batch_size = [episodes]``), each from its own seeded base, until every one has ended; each
episode's metrics come from the step it ended at (:func:`permqn.metrics.episode_metrics`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from permqn import maps as maps_lib
from permqn.config import RewardConfig
from permqn.envs import CoverageEnv
from permqn.metrics import METRICS, MISSION_METRICS, aggregate, episode_metrics

Policy = Callable[[TensorDictBase], TensorDictBase]


def run_episodes(env: CoverageEnv, policy: Policy, record_paths: bool = False) -> tuple[list, Optional[torch.Tensor]]:
    """Run one episode per env of the batch with ``policy`` (deterministic exploration).

    Args:
        env: a batched env (``batch_size = [B]``).
        policy: maps a TensorDict holding the env's observation keys to one with ``"action"``.
        record_paths: also return the positions ``[T + 1, B, 2]`` (for plots).

    Returns:
        The list of B metric dicts and the recorded positions (or ``None``).
    """
    B = env.B
    td = env.reset()
    done_before = torch.zeros(B, dtype=torch.bool, device=env.device)
    finals: list = [None] * B
    paths = [td["position"].clone()] if record_paths else None
    limit = int(env._max_steps.max()) + 1
    shield_steps = torch.zeros(B, dtype=torch.long)  # steps a permqn.safety.SafeReturn chose the action
    shielded = False
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(limit):
            td = env.step(policy(td))
            nxt = td["next"]
            done = nxt["done"].reshape(B)
            if "shield" in td.keys():
                shielded = True
                shield_steps += (td["shield"].reshape(B).cpu() & ~done_before.cpu()).long()
            first = (done & ~done_before).nonzero().reshape(-1).tolist()
            for b in first:
                finals[b] = episode_metrics(nxt[b], env.return_to_base)
                if shielded:
                    finals[b].update(shield_steps=float(shield_steps[b]), shielded=float(shield_steps[b] > 0))
            done_before |= done
            if record_paths:
                paths.append(nxt["position"].clone())
            if bool(done_before.all()):
                break
            td = nxt.exclude("reward", "done", "terminated", "truncated")
    if any(f is None for f in finals):  # cannot happen: max_steps truncates every episode
        raise RuntimeError("an episode did not end within max_steps")
    return finals, (torch.stack(paths) if record_paths else None)


def evaluate_maps(
    make_policy: Callable[[CoverageEnv], Policy],
    map_paths: Sequence[Path | str],
    *,
    episodes: int,
    seed: int,
    start: Optional[Sequence[int]] = None,
    budget_factor: float = 3.0,
    return_to_base: bool = False,
    random_maps: Optional[tuple] = None,
    reward: Optional[RewardConfig] = None,
    plot_dir: Optional[Path] = None,
    device: str | torch.device = "cpu",
    env_kwargs: Optional[dict] = None,
    progress: Optional[Callable[[str], None]] = None,
) -> tuple[dict, dict]:
    """Evaluate a policy on map files (and optionally on generated maps).

    Args:
        make_policy: builds the policy for an env (baselines and checkpoints alike).
        map_paths: map files.
        episodes: episodes per map.
        seed: base seed; map ``i`` uses ``seed + i`` so maps are independent and reproducible.
        start: base cell for every episode, else seeded random cells of the largest component.
        budget_factor: energy budget = ``budget_factor * n_free``.
        return_to_base: episodes only succeed back at the base.
        random_maps: ``(H, W, density, count)``: also evaluate on ``count`` generated maps.
        reward: reward config (only affects the logged reward parts).
        plot_dir: if set, a PNG per map is rendered (returned, written by the caller).
        device: torch device.
        env_kwargs: extra :class:`CoverageEnv` options (e.g. observation settings of a checkpoint).
        progress: called with a line of text per map.

    Returns:
        ``(result, figures)``: the JSON-shaped result of SPEC section 7 and ``{name: figure}``.
    """
    env_kwargs = dict(env_kwargs or {})
    env_kwargs.setdefault("include_known_map", True)
    sources: list = [(maps_lib.map_name(p), str(p)) for p in map_paths]
    if random_maps is not None:
        h, w, density, count = random_maps
        gen = torch.Generator().manual_seed(seed)
        grids = maps_lib.RandomMaps(int(h), int(w), float(density)).sample(int(count), gen)
        sources += [(f"random-{h}-{w}-{density}-{i}", grids[i].numpy()) for i in range(int(count))]
    per_map, figures = [], {}
    for i, (name, source) in enumerate(sources):
        t0 = time.perf_counter()
        env = CoverageEnv(
            source, batch_size=[episodes], start=start, budget_factor=budget_factor,
            return_to_base=return_to_base, seed=seed + i, device=device, reward=reward,
            map_name=name, **env_kwargs,
        )
        policy = make_policy(env)
        eps, paths = run_episodes(env, policy, record_paths=plot_dir is not None)
        agg = aggregate(eps)
        row = {"map": name, "n_free": eps[0]["n_free"], "episodes": episodes}
        metric_keys = METRICS + tuple(k for k in MISSION_METRICS if k in agg)
        row.update({k: agg[k] for k in metric_keys})
        row.update({f"{k}_std": agg[f"{k}_std"] for k in metric_keys})
        row["wall_s"] = time.perf_counter() - t0
        per_map.append(row)
        if plot_dir is not None:
            from permqn.plotting import plot_path

            figures[name] = plot_path(env, paths, episode=0, steps=int(eps[0]["steps"]), title=f"{name}: coverage {eps[0]['coverage']:.3f}")
        if progress is not None:
            progress(name)
    overall = aggregate(per_map)
    result = {
        "per_map": per_map,
        "aggregate": {k: overall[k] for k in METRICS + MISSION_METRICS if k in overall},
    }
    return result, figures
