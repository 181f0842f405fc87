"""DQN checkpoints: what a training checkpoint holds, exporting it, and the policy of one for ``eval.py``.

A ``kind: dqn`` checkpoint stores the config, the observation settings of the env it was trained in
(:func:`env_obs_kwargs`), the channel names and the Q-network's weights; a training checkpoint also
the optimizer, the loss (target network) and the counters that ``--resume`` needs
(:func:`training_state`). :func:`policy_from_checkpoint` rebuilds the greedy policy for any env with
those observation settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from permqn.common import checkpoint
from permqn.common.config import Config, from_dict, to_dict
from permqn.common.errors import InputError
from permqn.learners.dqn.network import qnet_from_checkpoint
from permqn.learners.dqn.policy import greedy_policy
from permqn.world.missions import HOME_SPARE_SCALE


def env_obs_kwargs(cfg: Config) -> dict:
    """The observation settings a checkpoint stores, so evaluation builds a matching env; for a
    mission model also the action set and the mission channels (``dock``, ``obs_home``,
    ``obs_home_guide``: only when one is on, so older checkpoints keep their four keys)."""
    out = {"obs_crop": int(cfg.env.obs_crop), "obs_scales": [int(s) for s in cfg.env.obs_scales],
           "obs_global": bool(cfg.env.obs_global), "obs_guide": bool(cfg.env.obs_guide)}
    e = cfg.env
    dock = bool(e.dock or e.recharge > 0)
    if dock or e.obs_home or e.obs_home_guide:
        out.update(dock=dock, obs_home=bool(e.obs_home), obs_home_guide=bool(e.obs_home_guide))
    if e.obs_home_guide and float(e.home_spare_steps) != HOME_SPARE_SCALE:  # older checkpoints: the default
        out["home_spare_steps"] = float(e.home_spare_steps)
    if e.obs_home_closer:
        out["obs_home_closer"] = True
    return out


def checkpoint_config(ckpt: dict, path: Path) -> Config:
    try:
        return from_dict(Config, ckpt["config"], str(path))
    except (KeyError, TypeError):
        raise InputError(path, "dqn checkpoint has no readable 'config'") from None


def policy_from_checkpoint(ckpt: dict, path: Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` for a ``kind: dqn`` checkpoint (used by ``eval.py``).

    ``env_kwargs`` are the observation settings the network was trained with (``obs_crop``,
    ``obs_scales``, ``obs_global``); ``make_policy(env)`` builds the greedy policy for any env built
    with them, on any map size (the Q-network input does not depend on the map).
    """
    path = Path(path)
    cfg = checkpoint_config(ckpt, path)
    env_kwargs = ckpt.get("env_kwargs")
    if not isinstance(env_kwargs, dict) or "qnet" not in ckpt:
        raise InputError(path, "dqn checkpoint lacks 'env_kwargs' or 'qnet'")
    stored = env_kwargs
    env_kwargs = {"obs_crop": int(stored["obs_crop"]), "obs_scales": tuple(stored["obs_scales"]),
                  "obs_global": bool(stored["obs_global"]),
                  "obs_guide": bool(stored.get("obs_guide", False))}
    for key in ("dock", "obs_home", "obs_home_guide", "obs_home_closer"):  # a mission model's actions and channels
        if key in stored:
            env_kwargs[key] = bool(stored[key])
    if "home_spare_steps" in stored:
        env_kwargs["home_spare_steps"] = float(stored["home_spare_steps"])
    memory_state = ckpt.get("memory")

    def make_policy(env):
        if list(env.channel_names) != list(ckpt.get("channel_names", env.channel_names)):
            raise InputError(path, "the env's observation channels differ from the checkpoint's")
        # the action set the network was trained with (a 4-action model also runs in a dock env: it
        # never docks; the shield does that for it)
        qnet = qnet_from_checkpoint(cfg, ckpt, path, env.n_channels, env.channel_names).to(env.device)
        memory = None
        if cfg.memory.enabled and memory_state:
            from permqn.paper.memory import TrajectoryMemory

            memory = TrajectoryMemory(cfg.memory.capacity, cfg.memory.mu, cfg.memory.retrieve_k)
            memory.load_state_dict(memory_state)
        return greedy_policy(cfg, qnet, env, memory, seed=int(ckpt.get("seed", 0)))

    return env_kwargs, make_policy


def export_checkpoint(src: str | Path, dst: str | Path) -> dict:
    """Copy a training checkpoint without its training-only state (optimizer, loss/target
    parameters): what ``permqn/data/models/cnn-dqn.pt`` ships. Returns the exported dict."""
    ckpt = torch.load(Path(src), map_location="cpu", weights_only=True)
    slim = weights_only(ckpt)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    checkpoint.save(slim, Path(dst))
    return slim


def training_state(cfg: Config, env, learner, memory, progress, replay_sampler: str, final: bool = False) -> dict:
    """The ``kind: dqn`` checkpoint of a training run: config, observation settings, channels,
    weights, optimizer and loss (target network) state, the counters of ``progress`` (a
    :class:`permqn.learners.dqn.train.Progress`), the trajectory memory and the replay sampler's kind."""
    return {
        "kind": "dqn", "version": 1, "config": to_dict(cfg), "seed": int(cfg.seed),
        "env_kwargs": env_obs_kwargs(cfg), "channel_names": list(env.channel_names),
        "in_channels": int(env.n_channels), "qnet": {k: v.cpu() for k, v in learner.qnet.state_dict().items()},
        "loss": {k: v.cpu() for k, v in learner.loss.state_dict().items()},
        "optimizer": learner.optimizer.state_dict(),
        "frames": int(progress.frames), "updates": int(progress.updates), "episodes": int(progress.episodes),
        "evals": int(progress.evals),
        "memory": memory.state_dict() if cfg.memory.enabled and len(memory) else {},
        "replay_sampler": replay_sampler, "final": bool(final), "best_score": float(progress.best_score),
        "update_debt": float(progress.update_debt),
    }


def weights_only(state: dict) -> dict:
    """``state`` without the optimizer and the loss (target network): a checkpoint for ``eval.py``,
    not for ``--resume``."""
    return {k: v for k, v in state.items() if k not in ("optimizer", "loss")}
