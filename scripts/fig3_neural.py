"""The paper's Fig. 3 study, redone for the neural mode: energy-aware weights (Eqs 8-10) against constant ones.

    python scripts/fig3_neural.py [--seeds 3] [--frames 150000] [--budgets 0.5 1.0 1.5 2.0] [--workers 2]

For each weighting and seed it trains the mission DQN of ``configs/dqn-mission.yaml`` (stage 1:
``return_to_base`` with the dock, budgets drawn in ``[0.5, 2.0]`` x n_free per episode, the warm
start from ``permqn/data/models/cnn-dqn.pt``) for ``--frames`` frames with ``reward.energy_aware`` on
or off (the constant weights are the config's ``[1.0, 0.1, 0.1]``; every other reward term, the
mission terms included, is the same in both), one run per seed. Each final model is then evaluated
with ``return_to_base`` at every budget of ``--budgets`` on the same shipped maps, bases and
episodes (``permqn.evaluation.episodes.evaluate_maps``, the engine of eval.py, no shield): return rate,
stranded rate, coverage at the end of the episode (at the base when it returned) and steps_ratio,
mean +- std over seeds. One model per seed is trained over the whole budget range (not one per
budget, as the tabular study does): that is how the mission model is trained. Writes
``docs/research/missions-fig3-neural.md`` and ``docs/research/missions-fig3-neural.png``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "configs" / "dqn-mission.yaml"
MAPS = ["empty-32-32", "random-32-32-10", "random-32-32-20", "random-64-64-20"]
WEIGHTS = (("energy-aware (Eqs 8-10)", "true"), ("constant", "false"))
COLS = ("returned", "stranded", "coverage", "steps_ratio")


def train_one(job) -> tuple:
    """Train one run (a subprocess of train.py, one torch thread); returns ``(key, checkpoint)``."""
    key, run_dir, overrides = job
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", str(CONFIG), "--run-dir", str(run_dir), *overrides]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return key, run_dir / "checkpoint.pt"


def evaluate_one(job) -> tuple:
    """Evaluate one final model at one budget with ``return_to_base`` (no shield)."""
    import torch

    from permqn.learners import checkpoint_policy
    from permqn.evaluation.episodes import evaluate_maps

    key, path, budget, episodes, seed = job
    torch.set_num_threads(1)
    env_kwargs, make = checkpoint_policy(path)
    env_kwargs["dock"] = True
    maps = [ROOT / "permqn" / "data" / "maps" / f"{m}.map" for m in MAPS]
    res, _ = evaluate_maps(make, maps, episodes=episodes, seed=seed, budget_factor=budget, return_to_base=True,
                           env_kwargs=env_kwargs)
    agg = res["aggregate"]
    return key, budget, {c: float(agg.get(c) or 0.0) for c in COLS}


def fmt(values) -> str:
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=150_000)
    p.add_argument("--budgets", nargs="*", type=float, default=[0.5, 1.0, 1.5, 2.0])
    p.add_argument("--episodes", type=int, default=2, help="episodes per map and budget")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="fig3n_"))
    jobs = []
    for label, aware in WEIGHTS:
        for seed in range(args.seeds):
            o = [f"reward.energy_aware={aware}", f"seed={seed}", f"train.total_frames={args.frames}",
                 f"train.eval_every={args.frames}", f"train.checkpoint_every={args.frames}", "train.keep_best=false",
                 "logging.tensorboard=false", "dqn.eval_missions=[[1.0, 0]]"]
            jobs.append(((label, seed), tmp / f"{aware}-{seed}", o))
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool:
        trained = pool.map(train_one, jobs, chunksize=1)
        t_train = time.perf_counter() - t0
        evals = [(key, path, b, args.episodes, 0) for key, path in trained for b in args.budgets]
        done = pool.map(evaluate_one, evals, chunksize=1)
    res: dict = {}
    for (label, _seed), budget, row in done:
        res.setdefault((budget, label), []).append(row)
    cmd = " ".join(["python", "scripts/fig3_neural.py", *(argv if argv is not None else sys.argv[1:])])
    md = ["# Fig. 3 study (neural): energy-aware weights vs constant weights", "",
          f"Regenerate: `{cmd}`. `configs/dqn-mission.yaml` (warm start from `permqn/data/models/cnn-dqn.pt`, "
          f"budgets drawn in [0.5, 2.0] x n_free, `return_to_base` with the dock) trained for {args.frames:,} "
          f"frames with `reward.energy_aware` true or false, {args.seeds} seeds; each final model evaluated "
          f"(greedy, the config's breaker, no shield) with `return_to_base` at each budget on "
          f"{', '.join(MAPS)} ({args.episodes} episodes per map, seed 0, the same bases for every model); "
          f"mean ± std over seeds. Training {t_train / 60:.1f} min, all {(time.perf_counter() - t0) / 60:.1f} min "
          f"of a 2-core CPU ({args.workers} workers, one torch thread each).", "",
          "| budget x n_free | weights | " + " | ".join(COLS) + " |", "|" + "---|" * (len(COLS) + 2)]
    for budget in args.budgets:
        for label, _ in WEIGHTS:
            rs = res[(budget, label)]
            md.append(f"| {budget} | {label} | " + " | ".join(fmt([r[c] for r in rs]) for c in COLS) + " |")
    text = "\n".join(md) + "\n"
    from permqn.common.checkpoint import atomic_write
    from permqn.evaluation.plotting import budget_curves

    atomic_write(ROOT / "docs" / "research" / "missions-fig3-neural.md", lambda f: f.write(text))
    budget_curves(res, args.budgets, [label for label, _ in WEIGHTS], ROOT / "docs" / "research" / "missions-fig3-neural.png",
                  title="{} (DQN, return_to_base)")
    print(text)


if __name__ == "__main__":
    main()
