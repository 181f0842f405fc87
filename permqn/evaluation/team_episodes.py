"""Greedy evaluation of a team policy on maps: the engine behind ``eval.py --robots K``.

The episodes of one map run side by side as the teams of one :class:`permqn.envs.team.TeamEnv`
(``batch_size = [episodes]``), each from its own seeded base (robot 0's base is drawn exactly as
the single-robot evaluation draws its base), until every team has ended; each episode's metrics
(:func:`permqn.evaluation.team_metrics.team_episode_metrics`) come from the step it ended at.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from permqn.common import maps as maps_lib
from permqn.envs.team import TeamEnv
from permqn.evaluation.episodes import map_sources
from permqn.evaluation.team_metrics import TEAM_METRICS, team_aggregate, team_combine, team_episode_metrics

Policy = Callable[[TensorDictBase], TensorDictBase]


def _episode(env: TeamEnv, td: TensorDictBase, b: int, returns: torch.Tensor) -> dict:
    """The metrics of team ``b`` from the step ``td`` its episode ended at."""
    a = td["agents"][b]
    col = lambda key: a[key].reshape(-1).tolist()  # noqa: E731
    makespan = int(td["makespan"][b, 0])
    return team_episode_metrics(
        n_free=float(td["n_free"][b, 0]), covered=float(td["n_visited"][b, 0]), shared=float(td["shared"][b, 0]),
        makespan=None if makespan < 0 else makespan, team_steps=float(td["team_step_count"][b, 0]),
        steps=col("step_count"), path=col("path_length"), energy_used=col("energy_used"), returned=col("at_base"),
        robot_blocks=col("robot_blocks"), bumps=col("bumps"), success=bool(env.team.outcome().success[b]),
        returns=returns[b].tolist())


def run_team_episodes(env: TeamEnv, policy: Policy, record: bool = False) -> tuple[list, Optional[dict]]:
    """Run one episode per team of the batch with ``policy`` (deterministic exploration).

    Returns:
        The B metric dicts, and with ``record`` team 0's recording: ``known`` (robot 0's known map
        after each step, ``[H, W]`` codes) and ``paths`` (``[T + 1, K, 2]``), cut at its end.
    """
    B = env.B
    td = env.reset()
    done_before = torch.zeros(B, dtype=torch.bool, device=env.device)
    finals: list = [None] * B
    observe = getattr(policy, "reads_observation", True)
    rec = dict(known=[env.team.known_map()[0, 0].cpu().numpy().copy()], paths=[env.team.pos[0].cpu().numpy().copy()]) \
        if record else None
    shield = torch.zeros(B, dtype=torch.long)
    shielded = False
    limit = int(env.world.max_steps.max()) + 1
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(limit):
            acted = policy(td)
            nxt = env.fast_step(acted.get(("agents", "action")), observation=observe)
            done = nxt["done"].reshape(B)
            if ("agents", "shield") in acted.keys(include_nested=True):
                shielded = True
                shield += (acted["agents", "shield"].sum(-1).cpu() * (~done_before).cpu()).long()
            if rec is not None and not bool(done_before[0]):
                rec["known"].append(env.team.known_map()[0, 0].cpu().numpy().copy())
                rec["paths"].append(env.team.pos[0].cpu().numpy().copy())
            returns = env.returns()
            for b in (done & ~done_before).nonzero().reshape(-1).tolist():
                finals[b] = _episode(env, nxt, b, returns)
                if shielded:
                    finals[b].update(shield_steps=float(shield[b]))
            done_before |= done
            if bool(done_before.all()):
                break
            td = nxt
    if any(f is None for f in finals):  # cannot happen: max_steps truncates every team
        raise RuntimeError("a team episode did not end within max_steps")
    if rec is not None:
        rec["paths"] = np.stack(rec["paths"])
    return finals, rec


def evaluate_team_maps(make_policy: Callable[[TeamEnv], Policy], map_paths: Sequence[Path | str], *, robots: int,
                       episodes: int, seed: int, start: Optional[Sequence[int]] = None, budget_factor: float = 3.0,
                       return_to_base: bool = False, random_maps: Optional[tuple] = None,
                       device: str | torch.device = "cpu", env_kwargs: Optional[dict] = None,
                       progress: Optional[Callable[[str], None]] = None, animate: bool = False,
                       cell_size: Optional[float] = None, memory_limit_gb: Optional[float] = None) -> tuple[dict, dict]:
    """Evaluate a team policy on map files (and generated maps), as
    :func:`permqn.evaluation.episodes.evaluate_maps` does for one robot: map ``i`` runs its
    ``episodes`` as the teams of one env seeded ``seed + i``.

    Returns:
        ``(result, figures)``: ``{"per_map": rows, "aggregate": ...}`` where each row holds the
        mean, std and count of every :data:`permqn.evaluation.team_metrics.TEAM_METRICS` entry
        (and ``per_episode``: each episode's metrics with the per-robot lists), the aggregate the
        mean over maps (:func:`~permqn.evaluation.team_metrics.team_combine`); ``figures`` maps
        ``NAME.gif`` to the frames of each map's first episode when ``animate``.
    """
    from permqn.evaluation.plotting import team_animation_frames

    env_kwargs = dict(env_kwargs or {})
    env_kwargs.setdefault("include_known_map", True)
    per_map, figures = [], {}
    for i, (name, source) in enumerate(map_sources(map_paths, random_maps, seed, episodes, memory_limit_gb)):
        t0 = time.perf_counter()
        label = name
        if not isinstance(source, np.ndarray):
            label = str(source)
            source = maps_lib.load_map(source, cell_size)
        maps_lib.check_memory(*source.shape, episodes * robots, memory_limit_gb, label)
        env = TeamEnv(source, robots=robots, batch_size=(episodes,), start=start, budget_factor=budget_factor,
                      return_to_base=return_to_base, seed=seed + i, device=device, map_name=label, **env_kwargs)
        eps, rec = run_team_episodes(env, make_policy(env), record=animate)
        row = {"map": name, "n_free": eps[0]["n_free"], "episodes": episodes, "robots": robots}
        agg = team_aggregate(eps)
        for suffix in ("", "_std", "_count"):
            row.update({f"{k}{suffix}": agg.get(f"{k}{suffix}") for k in TEAM_METRICS if k in agg})
        extra = [k for k in ("shield_steps",) if k in eps[0]]
        for k in extra:
            row[k] = float(np.mean([e[k] for e in eps]))
        row["per_episode"] = eps
        row["wall_s"] = time.perf_counter() - t0
        per_map.append(row)
        if animate:
            figures[f"{name}.gif"] = team_animation_frames(rec["known"], rec["paths"], env.coverable[0].cpu().numpy())
        if progress is not None:
            progress(name)
    return {"per_map": per_map, "aggregate": team_combine(per_map)}, figures
