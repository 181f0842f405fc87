"""Training the learned team explorer (``mode: team``, docs/teams.md#the-learned-team).

A run reads top to bottom (:func:`train`): the generated maps of each team size
(:func:`make_team_envs`), the start (:func:`initial_vector`: the window model's local block and
:data:`permqn.learners.team_window.START_PARAMS`), evolution strategies
(:func:`permqn.learners.es.evolve`) on the mean makespan ratio of whole team episodes, a held-out
score every ``team.eval_every`` generations (fixed maps of another seed, never trained on) logged
to TensorBoard with ``checkpoint.pt``, and at the end ``metrics.json``: the greedy team evaluation
of the final weights on the held-out maps of every team size. The shipped maps are never seen.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from permqn.common import checkpoint, names
from permqn.common.config import Config, to_dict
from permqn.common.errors import InputError
from permqn.common.maps import RandomMaps
from permqn.envs.team import TeamEnv
from permqn.evaluation.team_episodes import run_team_episodes
from permqn.evaluation.team_metrics import TEAM_METRICS, team_aggregate, team_combine
from permqn.learners import es, team_window, window
from permqn.world import kernels

#: Seed offset of the held-out maps (ours; the training maps use ``seed * 100_003 + generation``).
HOLDOUT_SEED = 1_000_000_007
#: Seed offset of the random search's maps.
SEARCH_SEED = 2_000_000_011


#: With ``team.grow_maps``, the team size whose maps keep the configured sides (ours).
GROW_REF = 4


def grown(source: RandomMaps, robots: int) -> RandomMaps:
    """``source`` with its sides multiplied by ``sqrt(robots / GROW_REF)`` (at least 2 cells): maps
    whose area per robot is the same for every team size (``team.grow_maps``)."""
    f = (int(robots) / GROW_REF) ** 0.5
    side = lambda lo_hi: tuple(max(2, round(x * f)) for x in lo_hi)  # noqa: E731
    return RandomMaps(side(source.height_range), side(source.width_range), source.density_range, style=source.style)


def make_team_envs(source: RandomMaps, robots: Sequence[int], teams: int, seed: int,
                   budget_factor: float = 3.0, device: str = "cpu", grow_maps: bool = False) -> dict[int, TeamEnv]:
    """One :class:`TeamEnv` of ``teams`` teams per team size in ``robots`` over generated maps
    (with ``grow_maps``, :func:`grown` per team size), with the known map the policy reads and the
    smallest observation the env allows."""
    return {int(K): TeamEnv(grown(source, K) if grow_maps else source, robots=int(K), batch_size=(int(teams),),
                            seed=int(seed), budget_factor=budget_factor, include_known_map=True, obs_crop=3,
                            device=device) for K in robots}


def initial_vector(init_from: str, learn_window: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``(x0, scales, window_weights, radius)``: the ES start (the window model's first block, when
    ``learn_window``, then the team weights), each entry's perturbation scale, and the window
    weights the policy uses when they are not learned."""
    path = names.model_path(init_from, "team.init_from")
    ckpt = checkpoint.read_checkpoint(path)
    if ckpt["kind"] != "window":
        raise InputError("team.init_from", f"must be a kind: window model, {path} is kind {ckpt['kind']}")
    radius = int(ckpt["radius"])
    w = torch.as_tensor(ckpt["weights"], dtype=torch.float64).numpy()[: window.block_size(radius)].copy()
    theta = team_window.encode(team_window.START_PARAMS)
    if learn_window:
        return np.concatenate([w, theta]), np.ones(w.shape[0] + theta.shape[0]), w, radius
    return theta, np.ones_like(theta), w, radius


def split(x: np.ndarray, w: np.ndarray, learn_window: bool) -> tuple[torch.Tensor, np.ndarray]:
    """``(window weights, team weights)`` of an ES vector (the team weights' logarithms last)."""
    if learn_window:
        return torch.from_numpy(x[: w.shape[0]].copy()), team_window.decode(x[w.shape[0]:])
    return torch.from_numpy(w), team_window.decode(x)


def extended_model(extend: str, w: np.ndarray, radius: int) -> dict:
    """The checkpoint of ``team.extend`` (a ``kind: team-window`` model whose local scorer is the
    run's, ``w`` of ``radius``): the rows an extending run keeps for small teams."""
    path = names.model_path(extend, "team.extend")
    ckpt = checkpoint.read_checkpoint(path)
    if ckpt["kind"] != team_window.KIND:
        raise InputError("team.extend", f"must be a kind: {team_window.KIND} model, {path} is kind {ckpt['kind']}")
    same = int(ckpt["radius"]) == radius and np.allclose(torch.as_tensor(ckpt["weights"]).numpy()[: w.shape[0]], w)
    if not same:
        raise InputError("team.extend", f"{path} has another local scorer than team.init_from: train both from the "
                                        "same window model")
    return ckpt


def random_search(x0: np.ndarray, fitness, robots: Sequence[int], seed: int, n: int, learn_window: bool,
                  w: np.ndarray) -> np.ndarray:
    """The best of ``x0`` and ``n`` team weight vectors drawn from ``team_window.PARAM_BOX``, each
    scored by ``fitness`` on the same training maps of every team size (a seed of their own: maps
    ES never draws)."""
    rng = np.random.default_rng([seed, 7])
    thetas = np.log(team_window.sample_params(rng, n))
    candidates = [x0] + [np.concatenate([w, th]) if learn_window else th for th in thetas]
    scores = [float(np.mean([fitness((K, SEARCH_SEED + seed), x) for K in robots])) for x in candidates]
    best = int(np.argmin(scores))
    print(f"random search: {n} samples, best {scores[best]:.4f} (the start {scores[0]:.4f})", flush=True)
    return candidates[best]


def train(cfg: Config, run_dir: Path, logger, resume: bool = False) -> dict:
    """Fit the team explorer by ES; write ``checkpoint.pt`` and ``metrics.json`` in ``run_dir``.

    Returns the ``metrics.json`` dict: the team evaluation's JSON shape (one row per team size, on
    the held-out maps) plus ``policy``, ``seed`` and a ``training`` summary.
    """
    if resume:
        raise InputError("--resume", "a team run (mode: team) cannot be resumed: start a new run")
    if kernels.numba is None:
        raise InputError("mode", "team needs numba (pip install numba): the team policy is compiled")
    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    t, e = cfg.team, cfg.env
    size = lambda v: tuple(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
    source = RandomMaps(size(e.random_height), size(e.random_width), size(e.obstacle_density), style=e.map_style)
    budget = float(e.budget_factor)  # one number in a team run (checked with the config)
    envs = make_team_envs(source, t.robots, t.teams, cfg.seed, budget, cfg.device, t.grow_maps)
    holdout = make_team_envs(source, t.robots, t.holdout_teams, cfg.seed, budget, cfg.device, t.grow_maps)
    x0, scales, w_fixed, radius = initial_vector(t.init_from, t.learn_window)
    holdout_seed = HOLDOUT_SEED + cfg.seed

    if t.extend is not None and t.learn_window:
        raise InputError("team.learn_window", "an extending run (team.extend) keeps the extended model's local "
                                              "scorer: must be false")

    def policy(x: np.ndarray) -> team_window.TeamWindowPolicy:
        w, p = split(x, w_fixed, t.learn_window)
        return team_window.TeamWindowPolicy(w, radius, p, shared=True, units=t.units)

    def fitness(state, x: np.ndarray) -> float:
        K, seed = state
        if K == 0:  # the held-out score: every team size
            return float(np.mean([team_window.makespan_ratios(env, policy(x), seed).mean() for env in holdout.values()]))
        return float(team_window.makespan_ratios(envs[K], policy(x), seed).mean())

    def draw(g: int):
        return int(t.robots[(g - 1) % len(t.robots)]), cfg.seed * 100_003 + g

    base = extended_model(t.extend, w_fixed, radius) if t.extend is not None else None
    extend_from = t.extend_from or min(t.robots)
    if base is not None:  # start from the weights the extended model gives this run's team size
        p0, _ = team_window.select_row(base["params"], base.get("units", "cells"),
                                       team_window.check_rows(base.get("by_robots", ())), extend_from)
        # a term the extended model has off (0: a model written before it) starts nearly off
        p0 = team_window.check_params(p0)
        x0 = team_window.encode(np.where(p0 > 0, p0, team_window.START_PARAMS))
    if t.random_samples > 0:  # a global look before the local search: ES alone stays near its start
        x0 = random_search(x0, fitness, t.robots, cfg.seed, t.random_samples, t.learn_window, w_fixed)
    start = fitness((0, holdout_seed), x0)
    print(f"team ES: {x0.shape[0]} weights, team sizes {list(t.robots)}, {t.teams} maps a generation; "
          f"held-out makespan ratio at the start {start:.4f}", flush=True)
    history: list = []
    train_info = dict(to_dict(cfg)["team"], start_holdout=start, map_style=e.map_style,
                      random_height=e.random_height, random_width=e.random_width, obstacle_density=e.obstacle_density)

    def save(x: np.ndarray) -> None:
        w, p = split(x, w_fixed, t.learn_window)
        if base is None:
            ckpt = team_window.to_checkpoint(w, radius, p, train_info, history, t.units)
        else:
            ckpt = team_window.with_rows(dict(base, extend_train=dict(train_info, extend_from=extend_from),
                                              extend_history=history), p, t.units, extend_from)
        checkpoint.save(ckpt, run_dir / "checkpoint.pt")

    def log(g: int, row: dict, x: np.ndarray) -> None:
        es.report(g, row, start, logger, "makespan_ratio")
        history.append(row)
        save(x)

    t0 = time.perf_counter()
    x, _ = es.evolve(draw, x0, fitness, generations=t.generations, population=t.population, sigma=t.sigma, lr=t.lr,
                     seed=cfg.seed, scales=scales, holdout=(0, holdout_seed), eval_every=t.eval_every, log=log)
    save(x)
    per_map = []
    for K, env in holdout.items():
        env.set_seed(holdout_seed)
        eps, _ = run_team_episodes(env, policy(x))
        agg = team_aggregate(eps)
        row = {"map": f"generated (K={K})", "robots": K, "episodes": len(eps), "per_episode": eps}
        for suffix in ("", "_std", "_count"):
            row.update({f"{k}{suffix}": agg.get(f"{k}{suffix}") for k in TEAM_METRICS if k in agg})
        per_map.append(row)
    w, p = split(x, w_fixed, t.learn_window)
    metrics = {"policy": str(run_dir / "checkpoint.pt"), "robots": list(t.robots), "seed": cfg.seed,
               "per_map": per_map, "aggregate": team_combine(per_map),
               "training": {"generations": t.generations, "seconds": time.perf_counter() - t0,
                            "start_holdout": start, "final_holdout": history[-1]["holdout"] if history else None,
                            "params": dict(zip(team_window.PARAM_NAMES, map(float, p)))}}
    checkpoint.write_json(run_dir / "metrics.json", metrics)
    return metrics
