"""Greedy evaluation of any policy on maps: the engine behind ``eval.py`` and ``metrics.json``.

Episodes of one map run side by side as the batch of one :class:`~permqn.envs.coverage.CoverageEnv`
(``batch_size = [episodes]``), each from its own seeded base, until every one has ended; each
episode's metrics come from the step it ended at (:func:`permqn.evaluation.metrics.episode_metrics`).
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
from permqn.common.config import RewardConfig
from permqn.envs.coverage import CoverageEnv
from permqn.evaluation.metrics import BOUND_METRICS, METRICS, MISSION_METRICS, aggregate, combine, episode_metrics

Policy = Callable[[TensorDictBase], TensorDictBase]


def run_episodes(env: CoverageEnv, policy: Policy, record_paths: bool = False,
                 on_step: Optional[Callable[[CoverageEnv], None]] = None) -> tuple[list, Optional[torch.Tensor]]:
    """Run one episode per env of the batch with ``policy`` (deterministic exploration).

    Args:
        env: a batched env (``batch_size = [B]``).
        policy: maps a TensorDict holding the env's observation keys to one with ``"action"``.
        record_paths: also return the positions ``[T + 1, B, 2]`` (for plots).
        on_step: called with the env after the reset and after every step (e.g. to record the
            known map for an animation).

    Returns:
        The list of B metric dicts and the recorded positions (or ``None``).
    """
    B = env.B
    td = env.reset()
    done_before = torch.zeros(B, dtype=torch.bool, device=env.device)
    finals: list = [None] * B
    paths = [td["position"].clone()] if record_paths else None
    if on_step is not None:
        on_step(env)
    limit = int(env.world.max_steps.max()) + 1
    observe = _reads_observation(policy)
    shield_steps = torch.zeros(B, dtype=torch.long)  # steps a permqn.planners.safety.SafeReturn chose the action
    shielded = False
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(limit):
            # env.fast_step returns what env.step(td)["next"] would, without torchrl's wrapping.
            acted = policy(td)
            nxt = env.fast_step(acted.get("action"), observation=observe, reward=False)
            done = nxt["done"].reshape(B)
            if "shield" in acted.keys():
                shielded = True
                shield_steps += (acted["shield"].reshape(B).cpu() & ~done_before.cpu()).long()
            first = (done & ~done_before).nonzero().reshape(-1).tolist()
            for b in first:
                finals[b] = episode_metrics(nxt[b], env.return_to_base)
                if shielded:
                    finals[b].update(shield_steps=float(shield_steps[b]), shielded=float(shield_steps[b] > 0))
            done_before |= done
            if record_paths:
                paths.append(nxt["position"].clone())
            if on_step is not None:
                on_step(env)
            if bool(done_before.all()):
                break
            td = nxt.exclude("reward", "done", "terminated", "truncated")
    if any(f is None for f in finals):  # cannot happen: max_steps truncates every episode
        raise RuntimeError("an episode did not end within max_steps")
    return finals, (torch.stack(paths) if record_paths else None)


def _reads_observation(policy) -> bool:
    """False for the classical baselines, a policy that says so (``reads_observation = False``, as
    :class:`permqn.learners.window.WindowPolicy`) and wrappers of them: they never read ``"observation"``."""
    from permqn.planners import classical as baselines
    from permqn.planners.safety import SafeReturn

    while isinstance(policy, SafeReturn):
        policy = policy.policy
    return getattr(policy, "reads_observation", True) and not isinstance(
        policy, (baselines.RandomPolicy, baselines.PlannerPolicy))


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
    animate: bool = False,
    cell_size: Optional[float] = None,
    memory_limit_gb: Optional[float] = None,
    workers: int = 1,
    backend: Optional[str] = None,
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
        random_maps: ``(H, W, density, count)`` or ``(H, W, density, count, style)``: also evaluate
            on ``count`` generated maps (``style`` of :class:`permqn.common.maps.RandomMaps`, ``iid`` by
            default; other styles are named ``rooms-H-W-...``).
        reward: reward config (only affects the logged reward parts).
        plot_dir: if set, a PNG per map is rendered (returned, written by the caller).
        device: torch device.
        env_kwargs: extra :class:`CoverageEnv` options (e.g. observation settings of a checkpoint).
        progress: called with a line of text per map.
        animate: also record episode 0 of each map as GIF frames (``figures[name + ".gif"]``, a
            list of RGB arrays; :func:`permqn.evaluation.plotting.save_gif` writes them).
        cell_size: coarsen map files (:func:`permqn.common.maps.load_map`).
        memory_limit_gb: limit of the memory guard (:func:`permqn.common.maps.check_memory`).
        workers: maps evaluated at once (1 = one after the other in this process); the result is
            the same for any number (see :func:`evaluate_map`).
        backend: ``process`` (a pool of ``workers`` processes on this machine) or ``ray`` (Ray
            tasks on the cluster of ``RAY_ADDRESS``, or a local Ray); ``None`` = ``ray`` when
            ``RAY_ADDRESS`` is set, else ``process``.

    Returns:
        ``(result, figures)``: the JSON-shaped result of docs/spec.md#command-line and ``{name: figure}``.
        Each map row and the aggregate hold ``METRIC``, ``METRIC_std`` and ``METRIC_count`` for
        every metric (a null-able metric, ``t90``/``t99``, counts only the episodes where it is
        defined), and for the mission metrics (:data:`permqn.evaluation.metrics.MISSION_METRICS`) the
        episodes have. The aggregate's ``METRIC`` is the mean over maps of the per-map means (maps
        where it is defined), as docs/spec.md#command-line asks; its ``METRIC_std`` and ``METRIC_count`` are
        over all episodes of all maps.
    """
    env_kwargs = dict(env_kwargs or {})
    env_kwargs.setdefault("include_known_map", True)
    sources = _map_sources(map_paths, random_maps, seed, episodes, memory_limit_gb)
    task = dict(make_policy=make_policy, episodes=episodes, seed=seed, start=start, budget_factor=budget_factor,
                return_to_base=return_to_base, reward=reward, plot=plot_dir is not None, animate=animate,
                device=device, env_kwargs=env_kwargs, cell_size=cell_size, memory_limit_gb=memory_limit_gb)
    per_map, figures = [], {}
    for (row, figs), (name, _) in zip(_map_results(task, sources, workers, backend), sources):
        per_map.append(row)
        figures.update(figs)
        if progress is not None:
            progress(name)
    result = {
        "per_map": per_map,
        "aggregate": combine(per_map),
    }
    return result, figures


def _map_sources(map_paths: Sequence[Path | str], random_maps: Optional[tuple], seed: int, episodes: int,
                 memory_limit_gb: Optional[float]) -> list:
    """``[(name, source)]`` of a run: the map files (``source`` their path), then the generated maps
    of ``random_maps`` (``source`` the obstacle array, drawn from ``seed``)."""
    sources: list = [(maps_lib.map_name(p), str(p)) for p in map_paths]
    if random_maps is not None:
        h, w, density, count, *rest = random_maps
        style = rest[0] if rest else "iid"
        # before the maps are drawn: all of them at once, then an env of `episodes` per map
        maps_lib.check_memory(int(h), int(w), episodes, memory_limit_gb, "random_maps", generated=int(count))
        gen = torch.Generator().manual_seed(seed)
        grids = maps_lib.RandomMaps(int(h), int(w), float(density), style=style).sample(int(count), gen)
        prefix = "random" if style == "iid" else style
        sources += [(f"{prefix}-{h}-{w}-{density}-{i}", grids[i].numpy()) for i in range(int(count))]
    return sources


#: The public name of the map list of a run (the team evaluation builds its maps the same way).
map_sources = _map_sources


def evaluate_map(task: dict, i: int, name: str, source) -> tuple[dict, dict]:
    """Evaluate map ``i`` of a run: the unit of work, serial or parallel.

    All ``episodes`` of the map run as the batch of one env seeded ``seed + i``, and the policy is
    built afresh for that env, so a map's row depends only on ``(seed, i)``: any number of workers,
    in any order, gives the serial run's rows (``wall_s`` aside, a time). Episodes are not split
    across workers: the batched env runs them together faster than separate processes would, and
    splitting would change the seeded base cells of today's runs.

    Returns:
        ``(row, figures)``: the map's row and its figures (``{name: PNG figure}``,
        ``{name + ".gif": frames}``), as asked by the task.
    """
    t0 = time.perf_counter()
    episodes = task["episodes"]
    if not isinstance(source, np.ndarray):  # a file: loaded (and coarsened) here
        label = str(source)
        source = maps_lib.load_map(source, task["cell_size"])
    else:
        label = name
    maps_lib.check_memory(*source.shape, episodes, task["memory_limit_gb"], label)
    env = CoverageEnv(
        source, batch_size=[episodes], start=task["start"], budget_factor=task["budget_factor"],
        return_to_base=task["return_to_base"], seed=task["seed"] + i, device=task["device"], reward=task["reward"],
        map_name=label, memory_limit_gb=task["memory_limit_gb"], **task["env_kwargs"],
    )
    policy = task["make_policy"](env)
    animate = task["animate"]
    known: list = []
    record = (lambda e: known.append(_known_map(e)[0].cpu().numpy().copy())) if animate else None
    eps, paths = run_episodes(env, policy, record_paths=task["plot"] or animate, on_step=record)
    agg = aggregate(eps)
    row = {"map": name, "n_free": eps[0]["n_free"], "episodes": episodes}
    agg.update(_bounds(source, env.world.base.cpu().tolist(), [e["n_free"] for e in eps]))
    metric_keys = METRICS + tuple(k for k in MISSION_METRICS if k in agg) + BOUND_METRICS
    for suffix in ("", "_std", "_count"):
        row.update({f"{k}{suffix}": agg[f"{k}{suffix}"] for k in metric_keys})
    row["wall_s"] = time.perf_counter() - t0
    figures: dict = {}
    steps0 = int(eps[0]["steps"])
    if task["plot"]:
        from permqn.evaluation.plotting import plot_path

        figures[name] = plot_path(env, paths, episode=0, steps=steps0, title=f"{name}: coverage {eps[0]['coverage']:.3f}")
    if animate:
        from permqn.evaluation.plotting import animation_frames

        figures[f"{name}.gif"] = animation_frames(known[: steps0 + 1], paths[: steps0 + 1, 0].cpu().numpy(),
                                                  env.coverable[0].cpu().numpy())
    return row, figures


def _bounds(grid: np.ndarray, bases: list, n_free: list) -> dict:
    """:data:`permqn.evaluation.metrics.BOUND_METRICS` of one map over its episodes' bases, in the
    shape of :func:`permqn.evaluation.metrics.aggregate` (mean, std, count)."""
    from permqn.planners.tour import steps_lower_bound

    steps = [float(steps_lower_bound(grid, base)) for base in bases]
    ratio = [s / max(float(n) - 1.0, 1.0) for s, n in zip(steps, n_free)]
    out = {}
    for key, values in (("steps_lower_bound", steps), ("steps_ratio_lower_bound", ratio)):
        v = np.asarray(values)
        out.update({key: float(v.mean()), f"{key}_std": float(v.std()), f"{key}_count": len(values)})
    return out


def _known_map(env) -> torch.Tensor:
    known = env.known_map
    return known() if callable(known) else known


# ----------------------------------------------------------------------------------------------
# Parallel evaluation
# ----------------------------------------------------------------------------------------------

#: The task of this worker process (set once by :func:`_init_worker`).
_WORKER_TASK: Optional[dict] = None


def _init_worker(payload: bytes) -> None:
    global _WORKER_TASK
    import cloudpickle  # a dependency of torchrl and tensordict

    torch.set_num_threads(1)
    _WORKER_TASK = cloudpickle.loads(payload)


def _worker_map(i: int, name: str, source):
    return evaluate_map(_WORKER_TASK, i, name, source)


def _map_results(task: dict, sources: list, workers: int, backend: Optional[str]):
    """Yield ``(row, figures)`` per source, in order: in this process, a process pool or Ray tasks."""
    import os

    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if backend is None:
        backend = "ray" if os.environ.get("RAY_ADDRESS") else "process"
    if backend not in ("process", "ray"):
        raise ValueError(f"backend must be 'process' or 'ray', got {backend!r}")
    workers = min(workers, len(sources))
    if workers <= 1:
        for i, (name, source) in enumerate(sources):
            yield evaluate_map(task, i, name, source)
        return
    import cloudpickle

    # the policy factory may be a closure (eval.py's): cloudpickle carries it to the workers
    payload = cloudpickle.dumps(task)
    if backend == "ray":
        from permqn.envs.collectors import require_ray

        ray = require_ray()
        if not ray.is_initialized():
            ray.init(log_to_driver=False)
        remote = ray.remote(num_cpus=1)(_ray_map)
        payload_ref = ray.put(payload)
        refs = {i: remote.remote(payload_ref, i, *sources[i]) for i in _largest_first(sources)}
        for i in range(len(sources)):
            yield ray.get(refs[i])
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=mp.get_context(_start_method()), initializer=_init_worker,
                             initargs=(payload,)) as pool:
        futures = {i: pool.submit(_worker_map, i, *sources[i]) for i in _largest_first(sources)}
        for i in range(len(sources)):
            yield futures[i].result()


def _start_method() -> str:
    """``fork`` on Linux while CUDA is not initialised (a worker starts in milliseconds with the
    parent's imports and compiled kernels, instead of seconds importing torch, torchrl and permqn
    again); ``spawn`` elsewhere (CUDA cannot be forked, macOS and Windows default to spawn)."""
    import sys

    if sys.platform.startswith("linux") and not torch.cuda.is_initialized():
        return "fork"
    return "spawn"


def _largest_first(sources: list) -> list[int]:
    """Source indices, biggest map first (file size or cell count as its cost): a pool that starts
    the long maps first finishes sooner (longest-processing-time order); results keep map order."""
    def size(source) -> int:
        if isinstance(source, np.ndarray):
            return int(source.size)
        try:
            return Path(source).stat().st_size
        except OSError:
            return 0
    return sorted(range(len(sources)), key=lambda i: -size(sources[i][1]))


def _ray_map(payload: bytes, i: int, name: str, source):
    import cloudpickle

    torch.set_num_threads(1)
    return evaluate_map(cloudpickle.loads(payload), i, name, source)
