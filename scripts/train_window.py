"""Train the window scorer by evolution strategies on whole episodes (permqn.learners.window).

    python scripts/train_window.py [--radius 2] [--far] [--generations 300] [--population 16]
        [--sigma 0.3] [--lr 0.03] [--robots 256] [--holdout 512] [--size 16 48] [--density 0 0.3]
        [--style iid|rooms|mixed] [--seed 0] [--out runs/models/window.pt] [--run-dir runs/window]

Starts from Warnsdorff's rule (``window.warnsdorff_weights``) and follows the ES gradient of the
mean steps_ratio on generated maps (fresh ``--robots`` maps every generation, sizes ``--size``
cells a side, obstacle density in ``--density``, energy budget 3 x n_free). Every 10 generations
(and at the first and last) the weights are scored on ``--holdout`` fixed generated maps (another seed; never trained on) and
logged to TensorBoard under ``--run-dir`` (``train/steps_ratio``, ``eval/steps_ratio``,
``eval/ratio_to_start``: against Warnsdorff's rule on the same maps, ``time/seconds``). The shipped
maps are never seen. The output ``--out`` is a ``kind: window`` checkpoint for ``permqn-eval --policy``,
written when the run ends (so a stopped retrain leaves an existing ``--out`` as it was); the run's
latest weights are rewritten at every evaluation to ``RUN_DIR/window.pt`` (a stopped run keeps them).
``--out`` is never a shipped model (``permqn/data/models``): the run ends by printing how to copy
the result there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common import names  # noqa: E402
from permqn.common.errors import InputError, cli_errors  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--radius", type=int, default=2, help="window radius R: (2R+1) x (2R+1) cells per candidate")
    p.add_argument("--far", action="store_true", help="also learn the choice among the far moves (a second block)")
    p.add_argument("--generations", type=int, default=300)
    p.add_argument("--population", type=int, default=16, help="antithetic pairs per generation")
    p.add_argument("--sigma", type=float, default=0.3, help="perturbation scale")
    p.add_argument("--lr", type=float, default=0.03, help="Adam step size")
    p.add_argument("--robots", type=int, default=256, help="maps (one robot each) per generation")
    p.add_argument("--holdout", type=int, default=512, help="fixed held-out maps")
    p.add_argument("--size", type=int, nargs=2, default=[16, 48], metavar=("MIN", "MAX"))
    p.add_argument("--density", type=float, nargs=2, default=[0.0, 0.3], metavar=("MIN", "MAX"))
    p.add_argument("--style", default="iid", choices=["iid", "rooms", "mixed"], help="generated map style (docs/maps.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="numba threads (0: all cores)")
    p.add_argument("--out", type=Path, default=ROOT / names.RETRAIN_DIR / "window.pt",
                   help="the kind: window checkpoint written at the end (default runs/models/window.pt)")
    p.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "window")
    args = p.parse_args(argv)
    for name in ("radius", "generations", "population", "robots", "holdout"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}", f"must be >= 1, got {getattr(args, name)}")
    if args.sigma <= 0 or args.lr <= 0:
        raise InputError("--sigma" if args.sigma <= 0 else "--lr", "must be > 0")
    names.check_not_shipped(args.out)
    if not (3 <= args.size[0] <= args.size[1]):
        raise InputError("--size", f"needs 3 <= MIN <= MAX, got {args.size}")
    if not (0.0 <= args.density[0] <= args.density[1] < 1.0):
        raise InputError("--density", f"needs 0 <= MIN <= MAX < 1, got {args.density}")

    from permqn.world import kernels

    if kernels.numba is None:
        raise InputError("scripts/train_window.py", "needs numba (pip install numba): the simulator is compiled")
    cores = kernels.numba.config.NUMBA_NUM_THREADS
    if not (0 <= args.threads <= cores):
        raise InputError("--threads", f"must be 0 (all cores) to {cores} on this machine, got {args.threads}")

    import torch

    from permqn.common import checkpoint
    from permqn.learners import es, window
    from permqn.envs.coverage import CoverageEnv
    from permqn.common.logging import RunLogger
    from permqn.common.maps import RandomMaps

    torch.set_num_threads(1)
    if args.threads > 0:
        kernels.numba.set_num_threads(args.threads)
    source = RandomMaps(tuple(args.size), tuple(args.size), tuple(args.density), style=args.style)

    def maps(batch: int, seed: int) -> CoverageEnv:
        # the simulator reads only the world's state: the smallest observation the env allows
        return CoverageEnv(source, batch_size=[batch], seed=seed, budget_factor=3.0, obs_crop=3, obs_scales=(1,),
                           obs_global=False)

    train_env, holdout_env = maps(args.robots, args.seed), maps(args.holdout, 1_000_003 + args.seed)

    def draw(generation: int) -> "window.WorldState":
        train_env.reset()  # fresh maps and bases every generation
        return window.WorldState(train_env.world)

    holdout_env.reset()
    holdout = window.WorldState(holdout_env.world)
    start = window.warnsdorff_weights(args.radius, args.far)
    base = float(window.simulate(holdout, start, args.radius).mean())
    print(f"{window.n_weights(args.radius, args.far)} weights; held-out maps: {args.holdout}; "
          f"Warnsdorff's rule (the start) {base:.4f}", flush=True)
    logger = RunLogger(args.run_dir, "window")
    logger.hparams({k: str(v) for k, v in vars(args).items()})

    train = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    train["start_holdout"] = base
    args.out.parent.mkdir(parents=True, exist_ok=True)
    history: list = []

    def log(g: int, row: dict, weights) -> None:
        es.report(g, row, base, logger, "steps_ratio")
        history.append(row)
        checkpoint.save(window.to_checkpoint(weights, args.radius, train, history), args.run_dir / "window.pt")

    weights, _ = window.evolve(draw, start, args.radius, generations=args.generations,
                                     population=args.population, sigma=args.sigma, lr=args.lr, seed=args.seed,
                                     holdout=holdout, log=log)
    logger.close()
    checkpoint.save(window.to_checkpoint(weights, args.radius, train, history), args.out)
    print(f"wrote {args.out}\n{names.trained_model_note(args.out)}")


if __name__ == "__main__":
    with cli_errors():
        main()
