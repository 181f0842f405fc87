"""Atomic file writes and checkpoint files: the one place runs write their outputs.

Every output of a run (``checkpoint.pt``, ``best.pt`` with ``best.json``, ``metrics.json``,
eval.py's JSON) is written to a temporary file in the same directory, flushed to disk and moved
over the old one with :func:`os.replace`, so a kill at any moment leaves either the old or the new
file, never a half-written one. Files are made group- and world-readable (``0o644``; ``mkstemp``
creates ``0o600`` files), as checkpoints are meant to be shared.

A checkpoint is a dict of tensors, numbers, strings and lists: it loads with
``torch.load(..., weights_only=True)`` (:func:`load`), which cannot run code from the file.

``best.pt`` and ``best.json`` are two files, and no file system replaces two files in one step.
:func:`save_with_json` therefore stores the JSON's content inside the checkpoint too (key
``"json"``) and writes the checkpoint last; :func:`repair_json` rewrites the JSON from the
checkpoint when the two disagree (after a kill between the two moves), so the pair a run resumes
from, or a user reads, is always one consistent step.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import torch

from permqn.common.errors import InputError

#: Permissions of every file written here: readable by the group and others.
FILE_MODE = 0o644


def atomic_write(path: str | Path, write: Callable[[Any], None], binary: bool = False) -> Path:
    """Write ``path`` atomically: ``write(f)`` fills a temporary file that then replaces ``path``.

    Args:
        path: the destination (its directory is created if needed).
        write: called with the open temporary file.
        binary: open the temporary file in binary mode.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically."""
    return atomic_write(path, lambda f: json.dump(data, f, indent=2))


def save(obj: dict, path: str | Path) -> Path:
    """``torch.save`` a checkpoint dict atomically (group-readable)."""
    return atomic_write(path, lambda f: torch.save(obj, f), binary=True)


def load(path: str | Path) -> dict:
    """Load a checkpoint with ``weights_only=True``; any problem is an :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt or foreign files
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(path, f"not a readable checkpoint ({first[:120]})") from None
    if not isinstance(ckpt, dict):
        raise InputError(path, "not a permqn checkpoint (not a dict)")
    return ckpt


def save_with_json(obj: dict, path: str | Path, json_path: str | Path, data: Any) -> None:
    """Write a checkpoint and its JSON summary as one step (see the module docstring).

    The JSON goes first, the checkpoint (which embeds the JSON under ``"json"``) last: a kill in
    between leaves a new JSON next to the old checkpoint, which :func:`repair_json` undoes.
    """
    write_json(json_path, data)
    save(dict(obj, json=data), path)


def repair_json(path: str | Path, json_path: str | Path) -> bool:
    """Make ``json_path`` agree with the JSON embedded in checkpoint ``path``; True if rewritten."""
    path, json_path = Path(path), Path(json_path)
    if not path.is_file():
        return False
    data = load(path).get("json")
    if data is None:
        return False
    try:
        current = json.loads(json_path.read_text())
    except (OSError, ValueError):
        current = None
    if current == data:
        return False
    write_json(json_path, data)
    return True


def read_checkpoint(path: str | Path) -> dict:
    """Load a permqn checkpoint with ``weights_only=True``; problems become :class:`InputError`."""
    ckpt = load(path)
    if ckpt.get("kind") not in ("tabular", "dqn", "window", "region-dqn", "team-window"):
        raise InputError(path, "not a permqn checkpoint (no 'kind' of tabular, dqn, window, region-dqn or "
                               "team-window)")
    return ckpt
