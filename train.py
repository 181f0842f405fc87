"""Train a PERM-QN agent from a config (SPEC section 7).

    python train.py [--config configs/NAME.yaml] [--run-dir DIR] [group.key=value ...]
    python train.py --resume DIR          # continue a stopped run

With no config it runs the documented default (a short tabular run). The run directory gets the
resolved ``config.yaml``, TensorBoard events (``tensorboard/``), ``checkpoint.pt`` and
``metrics.json`` (the final greedy evaluation, in eval.py's JSON shape).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import yaml

from permqn.config import Config, load_config, read_yaml, to_dict
from permqn.errors import InputError, cli_errors
from permqn.logging import RunLogger, flatten


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, help="YAML config (default: the built-in defaults)")
    p.add_argument("--run-dir", type=Path, help="output directory (default runs/{name}__{seed}__{time})")
    p.add_argument("--resume", type=Path, help="continue the run in this directory")
    p.add_argument("overrides", nargs="*", help="group.key=value overrides")
    return p.parse_args(argv)


def resolve_run(args: argparse.Namespace) -> tuple[Config, Path, bool]:
    """The config and run directory of a new or a resumed run."""
    if args.resume is not None:
        run_dir = args.resume
        cfg_file = run_dir / "config.yaml"
        if not (run_dir / "checkpoint.pt").is_file():
            raise InputError(run_dir / "checkpoint.pt", "no checkpoint to resume from")
        cfg = load_config(cfg_file, args.overrides, data=read_yaml(cfg_file))
        return cfg, run_dir, True
    cfg = load_config(args.config, args.overrides)
    if args.config is not None and cfg.name == "default":
        cfg.name = args.config.stem
    run_dir = args.run_dir or Path("runs") / f"{cfg.name}__{cfg.seed}__{int(time.time())}"
    return cfg, run_dir, False


def main(argv=None) -> None:
    args = parse_args(argv)
    cfg, run_dir, resume = resolve_run(args)
    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InputError("device", "CUDA was asked for but is not available")
    if cfg.mode == "tabular":
        from permqn.agents.tabular import train as run
    else:
        from permqn.agents.dqn import train as run
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    logger = RunLogger(run_dir, run_dir.name, enabled=cfg.logging.tensorboard)
    logger.hparams(flatten(to_dict(cfg)))
    try:
        metrics = run(cfg, run_dir, logger, resume=resume)
    finally:
        logger.close()
    agg = metrics["aggregate"]
    print(f"{run_dir}: coverage {agg['coverage']:.3f}, steps_ratio {agg['steps_ratio']:.3f}, "
          f"success {agg['success']:.2f} (metrics.json, checkpoint.pt, tensorboard/)")


if __name__ == "__main__":
    with cli_errors():
        main()
