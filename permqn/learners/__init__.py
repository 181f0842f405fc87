"""Agents: the exact tabular PERM-QN (:mod:`permqn.learners.tabular`), the neural one
(:mod:`permqn.learners.dqn`) and the window scorer trained on whole episodes
(:mod:`permqn.learners.window`), the learned team explorer (:mod:`permqn.learners.team_window`),
and loading any of them from a checkpoint for evaluation."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from permqn.common.checkpoint import read_checkpoint
from permqn.common.errors import InputError


def checkpoint_policy(path: str | Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` for a checkpoint: the env options the agent was trained with
    (observation or state encoding) and a factory building its greedy policy for an env."""
    ckpt = read_checkpoint(path)
    if ckpt["kind"] == "team-window":
        raise InputError(path, "is a team model: evaluate it with --robots K")
    if ckpt["kind"] == "tabular":
        from permqn.learners import tabular

        return tabular.policy_from_checkpoint(ckpt, Path(path))
    if ckpt["kind"] == "region-dqn":
        from permqn.learners import region_qnet

        return region_qnet.policy_from_checkpoint(ckpt, Path(path))
    if ckpt["kind"] == "window":
        from permqn.learners import window

        return window.policy_from_checkpoint(ckpt, Path(path))
    from permqn.learners.dqn.checkpoint import policy_from_checkpoint

    return policy_from_checkpoint(ckpt, Path(path))


def team_checkpoint_policy(path: str | Path) -> Callable:
    """``make_policy(env)`` for a team model's checkpoint (``kind: team-window``) over a TeamEnv."""
    ckpt = read_checkpoint(path)
    if ckpt["kind"] != "team-window":
        raise InputError(path, f"is a {ckpt['kind']} checkpoint, which drives one robot (leave out --robots, "
                               "or use a team policy)")
    from permqn.learners import team_window

    return team_window.policy_from_checkpoint(ckpt, Path(path))
