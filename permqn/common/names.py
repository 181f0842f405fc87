"""The shipped configs and models, by name as well as by path.

``--config dqn`` is ``configs/dqn.yaml`` and ``--policy cnn-default`` is the shipped
``cnn-default.pt``, whether permqn runs from a source checkout (the repository's ``configs/``) or
from an installed wheel (the same files as package data, ``permqn/data/configs``). A value that
names an existing file, or looks like a path (a ``/`` or a file suffix), is taken as a path.
"""

from __future__ import annotations

from pathlib import Path

from permqn.common.errors import InputError

PACKAGE_DIR = Path(__file__).resolve().parents[1]
#: The planners eval.py runs by name (:func:`permqn.planners.make_baseline`): the classical baselines,
#: then the privileged references that see the true map (``known-map``, the near-optimal tour, and
#: ``known-map-greedy``, the nearest-unvisited walk). Here, in a module with no heavy imports, so
#: that the command line checks a name before torch loads.
PLANNERS = ("random", "frontier", "warnsdorff", "boustrophedon", "known-map", "known-map-greedy", "nearest-region")
#: The team planners eval.py runs by name with --robots (:func:`permqn.planners.team.make_team_policy`).
TEAM_PLANNERS = ("frontier-team", "coordinated-frontier")
#: The shipped models (package data in both layouts).
MODEL_DIR = PACKAGE_DIR / "data" / "models"
#: Checkpoint kinds that drive a team (eval.py runs them with --robots, as the team planners).
TEAM_KINDS = ("team-window",)
#: The shipped models of those kinds (tested to match their files' kind).
TEAM_MODELS = ("team-es",)


def config_dir() -> Path:
    """Where the shipped configs are: package data in a wheel, else the checkout's ``configs/``."""
    installed = PACKAGE_DIR / "data" / "configs"
    return installed if installed.is_dir() else PACKAGE_DIR.parent / "configs"


def config_names() -> list[str]:
    return sorted(p.stem for p in config_dir().glob("*.yaml"))


def model_names() -> list[str]:
    return sorted(p.stem for p in MODEL_DIR.glob("*.pt"))


def _looks_like_path(value: str) -> bool:
    return "/" in value or "\\" in value or Path(value).suffix != "" or Path(value).exists()


def config_path(value: str | Path) -> Path:
    """A config by name (``dqn``) or path (``configs/dqn.yaml``); an unknown name is an
    :class:`InputError` listing the shipped ones. A path is returned as given (its reader checks it)."""
    value = str(value)
    if _looks_like_path(value):
        return Path(value)
    path = config_dir() / f"{value}.yaml"
    if not path.is_file():
        raise InputError("--config", f"no shipped config named {value!r} (shipped: {', '.join(config_names())}; "
                                     "or give a path to a YAML file)")
    return path


def is_team_model(value: str | Path) -> bool:
    """Whether ``--policy value`` is a checkpoint of a team policy (:data:`TEAM_KINDS`): a shipped
    model's name is read from the shipped file, a path from the file (torch loads only then)."""
    if not _looks_like_path(str(value)):
        return str(value) in TEAM_MODELS
    path = model_path(value)
    if not path.is_file():
        return False
    from permqn.common.checkpoint import load

    return load(path).get("kind") in TEAM_KINDS


def model_path(value: str | Path, key: str = "--policy") -> Path:
    """A shipped model by name (``cnn-default``) or a checkpoint path; an unknown name is an
    :class:`InputError` listing the shipped ones."""
    value = str(value)
    if _looks_like_path(value):
        return Path(value)
    path = MODEL_DIR / f"{value}.pt"
    if not path.is_file():
        raise InputError(key, f"no shipped model named {value!r} (shipped: {', '.join(model_names())}; "
                              "or give a path to a checkpoint .pt)")
    return path


#: Where the retraining scripts write a model by default: under ``runs/``, never over a shipped one.
RETRAIN_DIR = Path("runs") / "models"


def _shown(path: Path) -> str:
    """``path`` relative to the working directory when it is inside it (shorter to copy), else absolute."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def check_not_shipped(path: str | Path, key: str = "--out") -> Path:
    """``path`` unless it lies among the shipped models (a retrain never overwrites one): an
    :class:`InputError` saying to write under ``runs/`` and copy the result in."""
    path = Path(path)
    if path.resolve().parent == MODEL_DIR.resolve():
        raise InputError(key, f"{path} is a shipped model's place ({_shown(MODEL_DIR)}): write it under "
                              f"{RETRAIN_DIR}/ and copy it there once it is evaluated")
    return path


def trained_model_note(path: str | Path) -> str:
    """The lines printed after a retrain: how to evaluate the new model and how to ship it."""
    path = Path(path)
    name = path.stem
    return (f"  evaluate it: permqn-eval --policy {_shown(path)} --maps {_shown(PACKAGE_DIR / 'data' / 'maps')} "
            f"--episodes 3 --seed 0\n"
            f"  ship it:     cp {_shown(path)} {_shown(MODEL_DIR / (name + '.pt'))}   "
            f"(then --policy {name}; it replaces the shipped {name} if there is one)")
