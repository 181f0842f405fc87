"""Agents: the exact tabular PERM-QN (:mod:`permqn.agents.tabular`), the neural one
(:mod:`permqn.agents.dqn`) and the window scorer trained on whole episodes
(:mod:`permqn.agents.window`), and loading any of them from a checkpoint for evaluation."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from permqn.errors import InputError


def read_checkpoint(path: str | Path) -> dict:
    """Load a permqn checkpoint with ``weights_only=True``; problems become :class:`InputError`."""
    from permqn import checkpoint

    ckpt = checkpoint.load(path)
    if ckpt.get("kind") not in ("tabular", "dqn", "window"):
        raise InputError(path, "not a permqn checkpoint (no 'kind' of tabular, dqn or window)")
    return ckpt


def checkpoint_policy(path: str | Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` for a checkpoint: the env options the agent was trained with
    (observation or state encoding) and a factory building its greedy policy for an env."""
    ckpt = read_checkpoint(path)
    if ckpt["kind"] == "tabular":
        from permqn.agents import tabular

        return tabular.policy_from_checkpoint(ckpt, Path(path))
    if ckpt["kind"] == "window":
        from permqn.agents import window

        return window.policy_from_checkpoint(ckpt, Path(path))
    from permqn.agents import dqn

    return dqn.policy_from_checkpoint(ckpt, Path(path))
