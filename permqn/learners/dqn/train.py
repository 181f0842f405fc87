"""The DQN training loop (``mode: dqn``), built from factories and read top to bottom in :func:`train`.

A torchrl ``Collector`` steps the batched env (``env.batch_size`` robots, maps from ``env.map``:
``random`` = :class:`permqn.common.maps.RandomMaps` of mixed sizes and densities) with the policy
``ActionMask -> QValueActor -> EGreedyModule -> MemoryRecallModule``; each batch of
``dqn.frames_per_batch`` frames is written to the replay buffer (with its Eq 11 priority for the
``perm`` sampler), finished episodes go to the trajectory memory, and after ``dqn.warmup_frames``
frames gradient steps follow each batch. Every ``train.eval_every`` frames a greedy evaluation runs
(:func:`permqn.learners.dqn.evaluation.evaluate`), every ``train.checkpoint_every`` frames
``checkpoint.pt`` is written. Scalars go to TensorBoard under ``train/``, ``eval/`` and ``time/``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from permqn.common import checkpoint
from permqn.common.config import Config
from permqn.common.errors import InputError
from permqn.learners.dqn.buffer import make_replay_buffer, transitions, update_priorities
from permqn.learners.dqn.checkpoint import training_state, weights_only
from permqn.learners.dqn.evaluation import evaluate, selection_score
from permqn.learners.dqn.exploration import make_exploration
from permqn.learners.dqn.loss import Learner, build_learner, learner_update, learning_rate_at, updates_due
from permqn.learners.dqn.memory import InitFlag, TrajectoryRecorder, make_memory_module, signature_fn
from permqn.learners.dqn.network import init_from_checkpoint, make_actor
from permqn.learners.dqn.plotting import figure_rgb

#: Reward parts summed per episode for logging.
REWARD_PARTS = ("reward", "r_coverage", "r_energy", "r_path", "r_penalty", "r_terminal", "r_shaping")
#: Seed offset between collector workers: worker ``w`` seeds its env with ``seed + w * stride``
#: (worker 0 uses the ``direct`` backend's seed).
WORKER_SEED_STRIDE = 1_000_003


@dataclasses.dataclass
class Progress:
    """The counters of a run: what a checkpoint stores and ``--resume`` restores."""

    frames: int = 0
    updates: int = 0
    episodes: int = 0
    evals: int = 0
    best_score: float = -math.inf
    update_debt: float = 0.0  # the fraction of an update ``dqn.replay_ratio`` owes (:func:`updates_due`)


def train(cfg: Config, run_dir: Path, logger, resume: bool = False) -> dict:
    """Train the CNN Q-network (``mode: dqn``); writes ``checkpoint.pt`` and ``metrics.json``.

    ``resume`` restores the networks, optimizer, counters and memory from ``run_dir/checkpoint.pt``;
    the replay buffer is not checkpointed (it would be hundreds of MB) and refills during a new
    warm-up.

    Args:
        cfg: the run config (``mode: dqn``).
        run_dir: the run directory.
        logger: a :class:`permqn.common.logging.RunLogger`.
        resume: continue from ``run_dir/checkpoint.pt``.

    Returns:
        The final evaluation (``metrics.json``'s content).
    """
    from permqn.envs.collectors import as_rows

    run_dir = Path(run_dir)
    device = setup(cfg)
    progress, ckpt = resume_progress(cfg, run_dir) if resume else (Progress(), None)
    env = make_env(cfg, cfg.seed + progress.frames, device)
    learner = make_learner(cfg, env, device, init=ckpt is None)
    memory_module = make_memory_module(cfg, env.B, env.channel_names)
    memory = memory_module.memory
    if ckpt is not None:
        restore(learner, memory, ckpt)
    policy, egreedy, memory_key = make_policy(cfg, env, learner, memory_module, progress.frames, device)
    rb, rb_kind = make_replay_buffer(cfg.replay, seed=cfg.seed + progress.frames)
    rows = env.B * cfg.collector.workers  # robots of one collected batch, all workers together
    recorder = TrajectoryRecorder(rows, memory, signature_fn(env.channel_names)) if cfg.memory.enabled else None
    total = cfg.train.total_frames
    stop = min(total, cfg.train.stop_at) if cfg.train.stop_at > 0 else total
    collector = make_collector(cfg, env, policy, memory_key, progress.frames, device)
    save = functools.partial(save_run, cfg, run_dir, env, learner, memory, progress, rb_kind)

    bar = make_progress_bar(cfg, stop, progress.frames)
    tally = EpisodeTally(rows)
    clock = Clock(progress)
    next_eval = next_multiple(progress.frames, cfg.train.eval_every)
    next_ckpt = next_multiple(progress.frames, cfg.train.checkpoint_every)
    it = iter(collector)
    clock.mark()
    while progress.frames < stop:
        # ---- collection -------------------------------------------------------------------------
        data = as_rows(next(it))
        n = data.numel()
        progress.frames += n
        egreedy.step(n)
        ended = tally.feed(data)
        if recorder is not None:
            recorder.feed(data)
            if cfg.collector.backend != "direct":  # recalls fired in the workers come back in the batch
                memory.recalls += int(data["recalled"].sum())
        rb.extend(transitions(data.cpu(), cfg.replay, rb_kind, cfg.dqn.n_step, cfg.dqn.gamma))
        clock.collected()
        # ---- learning ---------------------------------------------------------------------------
        losses = learn(cfg, learner, rb, rb_kind, progress, n, device)
        # the new weights and the annealed epsilon reach the workers before their next batch
        collector.update_policy_weights_()
        clock.updated()
        # ---- logging, evaluation, checkpoints ---------------------------------------------------
        log_batch(logger, ended, losses, data, egreedy, rb, memory, learner, progress, clock)
        if bar is not None:
            bar.update(min(n, max(0, stop - bar.n)))
            bar.set_postfix(eps=f"{float(egreedy.eps):.2f}", eps_done=progress.episodes, refresh=False)
        if progress.frames >= next_eval:
            next_eval += cfg.train.eval_every
            periodic_evaluation(cfg, run_dir, learner, memory, logger, progress, save)
        if progress.frames >= next_ckpt:
            next_ckpt += cfg.train.checkpoint_every
            save()
        clock.mark()
    collector.shutdown()
    if bar is not None:
        bar.close()
    save(final=progress.frames >= total)
    return final_evaluation(cfg, run_dir, learner, memory, logger, progress.frames)


# ----------------------------------------------------------------------------------------------
# Set-up and factories
# ----------------------------------------------------------------------------------------------


def setup(cfg: Config) -> torch.device:
    """Threads (``dqn.threads``), the device and the global seed of a run; checks the options the
    loop needs. Returns the device."""
    if cfg.dqn.threads > 0:
        torch.set_num_threads(cfg.dqn.threads)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device", "CUDA was asked for but is not available")
    torch.manual_seed(cfg.seed)
    if cfg.env.batch_size < 1:
        raise InputError("env.batch_size", "dqn training needs a batched env (env.batch_size >= 1)")
    if cfg.dqn.n_step < 1:
        raise InputError("dqn.n_step", f"must be >= 1, got {cfg.dqn.n_step}")
    if not cfg.dqn.replay_ratio >= 0:
        raise InputError("dqn.replay_ratio", f"must be >= 0, got {cfg.dqn.replay_ratio}")
    return device


def resume_progress(cfg: Config, run_dir: Path) -> tuple[Progress, dict]:
    """``(progress, checkpoint)`` of the run to continue; reseeds the global generator with
    ``seed + frames`` (the env and the replay buffer are seeded the same way)."""
    from permqn.common.checkpoint import read_checkpoint

    ckpt = read_checkpoint(run_dir / "checkpoint.pt")
    if ckpt["kind"] != "dqn" or "optimizer" not in ckpt:
        raise InputError(run_dir / "checkpoint.pt", "not a resumable dqn training checkpoint")
    progress = Progress(frames=int(ckpt["frames"]), updates=int(ckpt["updates"]), episodes=int(ckpt["episodes"]),
                        evals=int(ckpt.get("evals", 0)), best_score=float(ckpt.get("best_score", -math.inf)),
                        update_debt=float(ckpt.get("update_debt", 0.0)))
    checkpoint.repair_json(run_dir / "best.pt", run_dir / "best.json")  # a kill between the two writes
    torch.manual_seed(cfg.seed + progress.frames)
    return progress, ckpt


def make_env(cfg: Config, seed: int, device):
    """The batched training env (:func:`permqn.envs.coverage.make_env`)."""
    from permqn.envs.coverage import make_env as make_coverage_env

    return make_coverage_env(cfg.env, cfg.reward, seed=seed, device=device)


def make_learner(cfg: Config, env, device, init: bool = True) -> Learner:
    """:func:`permqn.learners.dqn.loss.build_learner`; with ``init`` and ``dqn.init_from`` the
    network (and its target) starts from that checkpoint's weights."""
    learner = build_learner(cfg, env, device)
    if init and cfg.dqn.init_from:
        init_from_checkpoint(learner.qnet, cfg.dqn.init_from, env.channel_names)
        learner.loss.target_value_network_params.update_(learner.loss.value_network_params)
    return learner


def restore(learner: Learner, memory, ckpt: dict) -> None:
    """Load a training checkpoint's network, loss (target network), optimizer and memory."""
    learner.qnet.load_state_dict(ckpt["qnet"])
    learner.loss.load_state_dict(ckpt["loss"])
    learner.optimizer.load_state_dict(ckpt["optimizer"])
    if ckpt.get("memory"):
        memory.load_state_dict(ckpt["memory"])


def make_policy(cfg: Config, env, learner: Learner, memory_module, frames: int, device):
    """``(policy, egreedy, memory_key)``: the collecting policy ``[ActionMask] -> QValueActor ->
    EGreedyModule [-> InitFlag -> memory recall]``, its exploration module (stepped by the loop)
    and the key under which collector workers share the trajectory memory."""
    from permqn.envs.collectors import WorkerMemoryRecall

    greedy = make_actor(learner.qnet, env)
    mask, egreedy = make_exploration(cfg, env, frames, device)
    modules = ([mask] if mask is not None else []) + [greedy, egreedy]
    memory_key = f"dqn-{os.getpid()}-{id(memory_module.memory)}"
    if cfg.memory.enabled:
        direct = cfg.collector.backend == "direct"
        recall = memory_module if direct else WorkerMemoryRecall(memory_module, memory_key)
        modules += [InitFlag(), recall]
    return TensorDictSequential(*modules), egreedy, memory_key


def make_collector(cfg: Config, env, policy, memory_key: str, frames: int, device):
    """The collector of ``collector.backend`` (:func:`permqn.envs.collectors.make_collector`): the
    learner's own ``env`` (``direct``) or one env per worker (:func:`worker_env`)."""
    from permqn.envs import collectors

    backend, workers = cfg.collector.backend, cfg.collector.workers
    fpb, rows = cfg.dqn.frames_per_batch, env.B * workers
    if fpb % rows:
        raise InputError("dqn.frames_per_batch",
                         f"must be a multiple of env.batch_size x collector.workers ({rows}), got {fpb}")
    if backend == "direct":
        env_fns = env
    else:
        channels = list(env.channel_names)
        env_fns = [functools.partial(worker_env, cfg.env, cfg.reward, cfg.seed + frames + WORKER_SEED_STRIDE * w,
                                     device, memory_key, cfg.memory if cfg.memory.enabled else None, channels)
                   for w in range(workers)]
    return collectors.make_collector(backend, env_fns, policy, frames_per_batch=fpb, device=device,
                                     worker_cpus=cfg.collector.worker_cpus)


def worker_env(env_cfg, reward_cfg, seed: int, device, memory_key: str, memory_cfg, channel_names: list):
    """The env of one collector worker (``multi`` / ``ray``): the training env, plus the
    :class:`permqn.envs.collectors.EpisodeRecorder` that feeds the worker's trajectory memory."""
    from permqn.envs.collectors import EpisodeRecorder, with_recorder
    from permqn.envs.coverage import make_env as make_coverage_env
    from permqn.paper.memory import TrajectoryMemory

    # Built inside the worker process: seeding its global generator makes the worker's exploration
    # (EGreedyModule draws from it) reproducible, as the learner's own process is.
    torch.manual_seed(seed)
    env = make_coverage_env(env_cfg, reward_cfg, seed=seed, device=device)
    recorder = None
    if memory_cfg is not None:
        sig = signature_fn(channel_names)
        recorder = EpisodeRecorder(
            memory_key, lambda: TrajectoryMemory(memory_cfg.capacity, memory_cfg.mu, memory_cfg.retrieve_k),
            lambda memory: TrajectoryRecorder(env.B, memory, sig))
    return with_recorder(env, recorder)


def make_progress_bar(cfg: Config, stop: int, frames: int):
    """A tqdm bar over the frames to ``stop`` (``logging.progress``), else ``None``."""
    if not cfg.logging.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=stop, initial=min(frames, stop), unit="frames", dynamic_ncols=True, mininterval=2.0)


def next_multiple(frames: int, every: int) -> float:
    """The first multiple of ``every`` after ``frames`` (never, ``inf``, when ``every <= 0``)."""
    return (frames // every + 1) * every if every > 0 else math.inf


# ----------------------------------------------------------------------------------------------
# The steps of one collected batch
# ----------------------------------------------------------------------------------------------


class EpisodeTally:
    """The reward parts of each robot's running episode, summed over collected batches; the
    episodes that end come out as the rows logged under ``train/``."""

    def __init__(self, rows: int):
        self.acc = {k: torch.zeros(rows) for k in REWARD_PARTS}

    def feed(self, data: TensorDictBase) -> list[dict]:
        """Add a collected ``[rows, T]`` batch; returns one row per episode that ended in it."""
        nxt = data["next"]
        done = nxt["done"].reshape(data.shape)
        ended = []
        for t in range(data.shape[1]):
            for k in REWARD_PARTS:
                self.acc[k] += nxt[k][:, t].reshape(-1).cpu()
            d = done[:, t].cpu()
            if d.any():
                for b in d.nonzero().reshape(-1).tolist():
                    ended.append(self.episode_row(nxt[b, t], b))
                    for k in REWARD_PARTS:
                        self.acc[k][b] = 0.0
        return ended

    def episode_row(self, last: TensorDictBase, b: int) -> dict:
        """The logged row of robot ``b``'s episode that ended with the step data ``last``."""
        n_free = float(last["n_free"].reshape(-1)[0])
        row = {"coverage": float(last["coverage"].reshape(-1)[0]),
               "steps_ratio": float(last["step_count"].reshape(-1)[0]) / max(n_free - 1, 1.0),
               "steps": float(last["step_count"].reshape(-1)[0]),
               "n_free": n_free}
        if "stranded" in last.keys():  # a mission episode
            row.update(returned=float(last["at_base"].reshape(-1)[0]),
                       stranded=float(last["stranded"].reshape(-1)[0]))
        row.update({("episode_reward" if k == "reward" else k): float(self.acc[k][b]) for k in REWARD_PARTS})
        return row


def learn(cfg: Config, learner: Learner, rb, rb_kind: str, progress: Progress, n: int, device) -> list[float]:
    """The gradient steps after a batch of ``n`` new frames (none during the warm-up or while the
    buffer holds less than a minibatch): the scheduled learning rate, :func:`updates_due` updates,
    each followed by its priority update. Returns the losses."""
    losses: list[float] = []
    if progress.frames < cfg.dqn.warmup_frames or len(rb) < cfg.replay.batch_size:
        return losses
    lr = learning_rate_at(cfg.dqn.lr, cfg.dqn.lr_end, progress.frames, cfg.train.total_frames)
    for group in learner.optimizer.param_groups:
        group["lr"] = lr
    n_updates = updates_due(cfg.dqn, n, progress.update_debt)
    progress.update_debt += n * cfg.dqn.replay_ratio - n_updates if cfg.dqn.replay_ratio > 0 else 0.0
    for _ in range(n_updates):
        batch = rb.sample().to(device)
        losses.append(learner_update(learner, batch)["loss"])
        progress.updates += 1
        update_priorities(rb, rb_kind, batch, cfg.replay)
    return losses


class Clock:
    """Wall time of a run's collection and learning, for the ``time/`` scalars."""

    def __init__(self, progress: Progress):
        self.start, self.frames_start, self.updates_start = time.perf_counter(), progress.frames, progress.updates
        self.collect = self.update = 0.0
        self._mark = self.start

    def mark(self) -> None:
        """Collection starts now."""
        self._mark = time.perf_counter()

    def collected(self) -> None:
        """Collection ends and learning starts now."""
        now = time.perf_counter()
        self.collect += now - self._mark
        self._mark = now

    def updated(self) -> None:
        """Learning ends now."""
        self.update += time.perf_counter() - self._mark

    def scalars(self, progress: Progress) -> dict:
        frames, updates = progress.frames - self.frames_start, progress.updates - self.updates_start
        wall = time.perf_counter() - self.start
        return {
            "time/env_steps_per_s": frames / max(wall, 1e-9),
            "time/collect_s": self.collect, "time/update_s": self.update,
            "time/collect_ms_per_frame": 1e3 * self.collect / max(frames, 1),
            "time/update_ms": 1e3 * self.update / max(updates, 1) if updates > 0 else None,
        }


def log_batch(logger, ended: list, losses: list, data: TensorDictBase, egreedy, rb, memory, learner: Learner,
              progress: Progress, clock: Clock) -> None:
    """The ``train/`` scalars of the episodes that ended and of the batch, and the ``time/`` ones."""
    frames = progress.frames
    for row in ended:
        progress.episodes += 1
        logger.scalars({f"train/{k}": v for k, v in row.items()}, frames)
    logger.scalars({
        "train/loss": float(np.mean(losses)) if losses else None,
        "train/epsilon": float(egreedy.eps), "train/buffer_size": len(rb),
        "train/recalls": memory.recalls, "train/memory_size": len(memory), "train/episodes": progress.episodes,
        "train/updates": progress.updates, "train/lr": float(learner.optimizer.param_groups[0]["lr"]),
        "train/recall_rate": float(data["recalled"].float().mean()) if "recalled" in data.keys() else None,
        **clock.scalars(progress),
    }, frames)


# ----------------------------------------------------------------------------------------------
# Evaluation and checkpoints
# ----------------------------------------------------------------------------------------------


def save_run(cfg: Config, run_dir: Path, env, learner: Learner, memory, progress: Progress, rb_kind: str,
             final: bool = False, best: Optional[dict] = None) -> None:
    """Write ``checkpoint.pt`` (atomically); with ``best`` (the evaluation that made it the best)
    ``best.pt`` and ``best.json`` instead, weights only (a checkpoint for eval.py, not for
    ``--resume``)."""
    state = training_state(cfg, env, learner, memory, progress, rb_kind, final)
    if best is not None:
        checkpoint.save_with_json(weights_only(state), run_dir / "best.pt", run_dir / "best.json", best)
        return
    checkpoint.save(state, run_dir / "checkpoint.pt")


def periodic_evaluation(cfg: Config, run_dir: Path, learner: Learner, memory, logger, progress: Progress,
                        save) -> None:
    """The greedy evaluation every ``train.eval_every`` frames: ``eval/`` scalars, a path image
    every ``logging.image_every`` evaluations, and ``best.pt`` when ``train.keep_best`` and the
    score (:func:`permqn.learners.dqn.evaluation.selection_score`) is the best so far."""
    progress.evals += 1
    every = cfg.logging.image_every
    want_img = every > 0 and progress.evals % every == 1 % every
    res, figs = evaluate(cfg, learner.qnet, memory if cfg.memory.enabled else None, cfg.seed, plot=want_img)
    agg = res["aggregate"]
    keys = ("coverage", "steps_ratio", "success", "t90", "revisits", "bumps")
    logger.scalars({f"eval/{k}": agg[k] for k in keys}, progress.frames)
    if cfg.train.keep_best and selection_score(agg) > progress.best_score:
        progress.best_score = selection_score(agg)
        save(best={"policy": str(run_dir / "best.pt"), "frames": int(progress.frames), "score": progress.best_score,
                   **res})
    if figs:
        logger.image("eval/path", figure_rgb(next(iter(figs.values()))), progress.frames)
    for f in list(figs.values())[1:]:
        figure_rgb(f)


def final_evaluation(cfg: Config, run_dir: Path, learner: Learner, memory, logger, frames: int) -> dict:
    """The greedy evaluation at the end of a run: ``eval/final_`` scalars and ``metrics.json``."""
    result, figs = evaluate(cfg, learner.qnet, memory if cfg.memory.enabled else None, cfg.seed)
    for f in figs.values():
        figure_rgb(f)
    result = {"policy": str(run_dir / "checkpoint.pt"), "seed": int(cfg.seed), **result}
    logger.scalars({f"eval/final_{k}": result["aggregate"][k] for k in ("coverage", "steps_ratio", "success")}, frames)
    checkpoint.write_json(run_dir / "metrics.json", result)
    return result
