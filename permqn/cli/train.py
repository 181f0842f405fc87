"""Train a PERM-QN agent from a config (docs/spec.md#command-line).

    permqn-train [--config NAME|FILE.yaml] [--run-dir DIR] [group.key=value ...]
    permqn-train --resume DIR [train.episodes=N ...]   # continue a stopped run

(``python train.py ...`` in a checkout is the same command.) ``--config`` takes a shipped config's
name (``dqn``, ``tabular``, ...) or a YAML file. With no config it runs the documented default,
``tabular-plus`` (about a minute on two cores, ending at full coverage). The run directory gets the
resolved ``config.yaml``, TensorBoard events (``tensorboard/``), ``checkpoint.pt`` and
``metrics.json`` (the final greedy evaluation, in permqn-eval's JSON shape).

Everything that can be checked (config types and ranges, map files, the base, the memory
estimate, a resumed run's compatibility) is checked before the run directory is created. A run
that fails later removes what it created if no checkpoint was written yet; otherwise it keeps the
directory (it can be resumed) and writes the error to ``FAILED`` in it.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import yaml

from permqn.common.config import Config, load_config, read_yaml, to_dict
from permqn.common import names
from permqn.common.errors import InputError, cli_errors

#: The run of ``permqn-train`` with no ``--config`` (and of ``make train``): a shipped config's name.
DEFAULT_CONFIG = "tabular-plus"
#: Keys a ``--resume`` may change: how long to train, how often to evaluate, log and save.
RESUMABLE_PREFIXES = ("train.episodes", "train.total_frames", "train.stop_at", "train.checkpoint_every",
                      "train.eval_every", "train.eval_episodes", "train.eval_maps", "train.keep_best",
                      "logging.", "dqn.threads", "device")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: permqn-train --config dqn --run-dir runs/my-dqn train.total_frames=50000")
    p.add_argument("--config", metavar="NAME|FILE",
                   help=f"a shipped config ({', '.join(names.config_names())}) or a YAML file "
                        f"(default: {DEFAULT_CONFIG})")
    p.add_argument("--run-dir", type=Path, metavar="DIR",
                   help="output directory (default runs/NAME__SEED__TIME)")
    p.add_argument("--resume", type=Path, metavar="DIR", help="continue the stopped run in this directory")
    p.add_argument("overrides", nargs="*", metavar="group.key=value",
                   help="override a config value (the value is read as YAML), e.g. train.episodes=64")
    return p.parse_args(argv)


def _get(data: dict, key: str):
    node = data
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def check_resume_overrides(saved: Config, resumed: Config, overrides: list[str]) -> None:
    """An override on ``--resume`` may only change :data:`RESUMABLE_PREFIXES` keys."""
    old, new = to_dict(saved), to_dict(resumed)
    for item in overrides:
        key = item.split("=", 1)[0]
        if key.startswith(RESUMABLE_PREFIXES) or key in RESUMABLE_PREFIXES:
            continue
        if _get(old, key) != _get(new, key):
            raise InputError(key, f"cannot change on --resume: the checkpoint was trained with "
                                  f"{_get(old, key)!r} (a resumed run may change train.episodes, "
                                  "train.total_frames, train.stop_at, eval/checkpoint intervals and logging.*)")


def resolve_run(args: argparse.Namespace) -> tuple[Config, Path, bool]:
    """The config and run directory of a new or a resumed run (nothing is written)."""
    if args.resume is not None:
        run_dir = args.resume
        cfg_file = run_dir / "config.yaml"
        if not (run_dir / "checkpoint.pt").is_file():
            raise InputError(run_dir / "checkpoint.pt", "no checkpoint to resume from")
        data = read_yaml(cfg_file)
        saved = load_config(cfg_file, [], data=data)
        cfg = load_config(cfg_file, args.overrides, data=data)
        check_resume_overrides(saved, cfg, args.overrides)
        return cfg, run_dir, True
    config = names.config_path(args.config if args.config is not None else DEFAULT_CONFIG)
    cfg = load_config(config, args.overrides)
    if cfg.name == "default":
        cfg.name = config.stem
    run_dir = args.run_dir or Path("runs") / f"{cfg.name}__{cfg.seed}__{int(time.time())}"
    return cfg, run_dir, False


def preflight(cfg: Config, resume: bool = False) -> None:
    """Check what a run will read before anything is written: device, maps, base, memory, and the
    checkpoint a new DQN run starts from (``dqn.init_from``: a path or a shipped model's name)."""
    from permqn.common import maps

    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InputError("device", "CUDA was asked for but is not available")
    batch = {"tabular": cfg.tabular.robots, "team": cfg.team.teams * max(cfg.team.robots)}.get(cfg.mode, cfg.env.batch_size)
    if cfg.env.map == "random":
        h, w = maps.RandomMaps(cfg.env.random_height, cfg.env.random_width, cfg.env.obstacle_density).max_shape
        maps.check_memory(h, w, batch, cfg.env.memory_limit_gb, "env.random_height")
    else:
        grid = maps.load_map(cfg.env.map, cfg.env.cell_size)
        maps.validate_map(grid, cfg.env.map, cfg.env.start)
        maps.check_memory(*grid.shape, batch, cfg.env.memory_limit_gb, cfg.env.map)
    episodes = cfg.train.eval_episodes  # the greedy evaluations: an env of this batch per map
    for path in maps.list_maps(cfg.train.eval_maps) if cfg.train.eval_maps else []:
        grid = maps.load_map(path, cfg.env.cell_size)
        maps.validate_map(grid, path)
        maps.check_memory(*grid.shape, episodes, cfg.env.memory_limit_gb, path)
    if cfg.mode == "dqn":
        for h, w, _, count in cfg.dqn.eval_random:
            maps.check_memory(h, w, episodes, cfg.env.memory_limit_gb, "dqn.eval_random", generated=count)
    if cfg.mode == "team":
        if resume:
            raise InputError("--resume", "a team run (mode: team) cannot be resumed: start a new run")
        init = names.model_path(cfg.team.init_from, "team.init_from")
        if not init.is_file():
            raise InputError("team.init_from", f"no such checkpoint: {init}")
    if cfg.mode == "dqn" and cfg.dqn.init_from and not resume:
        init = names.model_path(cfg.dqn.init_from, "dqn.init_from")
        if not init.is_file():
            raise InputError("dqn.init_from", f"no such checkpoint: {init}")


def next_steps(run_dir: Path, cfg: Config, metrics: dict) -> str:
    """The lines printed after a run: where its outputs are and what to try next."""
    training = metrics.get("training", {})
    if cfg.mode == "team":
        return (f"  TensorBoard: tensorboard --logdir {run_dir / 'tensorboard'}\n"
                f"  checkpoint:  {run_dir / 'checkpoint.pt'}   metrics: {run_dir / 'metrics.json'}\n"
                f"  next:        permqn-eval --policy {run_dir / 'checkpoint.pt'} --robots 4 --random 32 32 0.2 3 "
                f"--episodes 1 --seed 0 --gif team.gif")
    if "train_map" in training:  # a Q-table: its own map, from its base
        start = " ".join(str(v) for v in training["start"])
        maps_arg = f"--maps {training['train_map']} --start {start} --episodes 1"
    else:
        maps_arg = "--random 24 24 0.1 3 --episodes 1"
    return (f"  TensorBoard: tensorboard --logdir {run_dir / 'tensorboard'}\n"
            f"  checkpoint:  {run_dir / 'checkpoint.pt'}   metrics: {run_dir / 'metrics.json'}\n"
            f"  next:        permqn-eval --policy {run_dir / 'checkpoint.pt'} {maps_arg} "
            f"--seed 0 --plot plots/ --animate plots/")


def main(argv=None) -> None:
    args = parse_args(argv)
    cfg, run_dir, resume = resolve_run(args)
    preflight(cfg, resume)
    if cfg.mode == "tabular":
        from permqn.learners.tabular import train as run
    elif cfg.mode == "team":
        from permqn.learners.team_train import train as run
    else:
        from permqn.learners.dqn import train as run
    from permqn.common.logging import RunLogger, flatten

    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        (run_dir / "FAILED").unlink(missing_ok=True)
        (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
        logger = RunLogger(run_dir, run_dir.name, enabled=cfg.logging.tensorboard)
        try:
            logger.hparams(flatten(to_dict(cfg)))
            metrics = run(cfg, run_dir, logger, resume=resume)
        finally:
            logger.close()
    except BaseException as err:
        if created and not (run_dir / "checkpoint.pt").exists():
            shutil.rmtree(run_dir, ignore_errors=True)  # nothing worth keeping: leave nothing behind
        else:
            (run_dir / "FAILED").write_text(f"{type(err).__name__}: {err}\n")
        raise
    agg = metrics["aggregate"]
    ok = "success" if agg["success"] >= 0.99 else "done"
    ratio = ("makespan_ratio", agg["makespan_ratio"]) if cfg.mode == "team" else ("steps_ratio", agg["steps_ratio"])
    print(f"{ok}: {run_dir}: coverage {agg['coverage']:.3f}, {ratio[0]} {ratio[1]:.3f}, "
          f"success {agg['success']:.2f} (greedy evaluation, metrics.json)")
    print(next_steps(run_dir, cfg, metrics))


def run() -> None:
    """The ``permqn-train`` console command: :func:`main` with one-line errors (exit code 2)."""
    with cli_errors():
        main()


if __name__ == "__main__":
    run()
