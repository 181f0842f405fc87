"""The paper's Fig. 3 study, redone (tabular): energy-aware weights (Eqs 8-10) against constant ones.

    python scripts/fig3_study.py [--seeds 3] [--budgets 0.5 1.0 1.5 2.0] [--workers 1]

For each budget (x n_free) and each weighting it trains the tabular PERM-QN of
``configs/tabular-plus.yaml`` (shortened as in ``bench/ablation_tabular.py``'s energy study: full
PERM-QN, replay and memory on, battery in the state) on the ablation's random 16x16 map with
``return_to_base``, one run per seed, and reports the greedy evaluation (``metrics.json``): return
rate, success, coverage at the end of the episode (at the base when it returned) and steps_ratio,
mean +- std over seeds. Writes ``docs/research/missions-fig3.md`` and ``docs/research/missions-fig3.png``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.ablation_tabular import SHORT, fmt, make_maps, run_one  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--budgets", nargs="*", type=float, default=[0.5, 1.0, 1.5, 2.0])
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    maps = make_maps(Path(tempfile.mkdtemp(prefix="fig3_")))
    jobs = []
    for budget in args.budgets:
        for label, aware in (("energy-aware (Eqs 8-10)", "true"), ("constant", "false")):
            for seed in range(args.seeds):
                o = SHORT["tabular-plus"] + [f"env.budget_factor={budget}", "env.return_to_base=true",
                                             "tabular.battery_bins=4", f"reward.energy_aware={aware}",
                                             f"env.map={maps['random 16x16']}", f"seed={seed}"]
                jobs.append(((budget, label), "tabular-plus", o))
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            done = pool.map(run_one, jobs, chunksize=1)
    else:
        done = [run_one(j) for j in jobs]
    res: dict = {}
    for r in done:
        res.setdefault(r["key"], []).append(r)
    cols = ("returned", "success", "coverage", "steps_ratio")
    cmd = " ".join(["python", "scripts/fig3_study.py", *(argv if argv is not None else sys.argv[1:])])
    md = ["# Fig. 3 study (tabular): energy-aware weights vs constant weights", "",
          f"Regenerate: `{cmd}`. `configs/tabular-plus.yaml` + `{' '.join(SHORT['tabular-plus'])} "
          "env.return_to_base=true tabular.battery_bins=4`, then `env.budget_factor` set to the row's budget, the "
          f"random 16x16 map of `bench/ablation_tabular.py`, {args.seeds} seeds, mean ± std over seeds of "
          f"the greedy evaluation. Wall {(time.perf_counter() - t0) / 60:.1f} min on a shared 2-core CPU.", "",
          "| budget x n_free | weights | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 2)]
    for (budget, label), rs in res.items():
        md.append(f"| {budget} | {label} | " + " | ".join(fmt([r[c] for r in rs]) for c in cols) + " |")
    text = "\n".join(md) + "\n"
    (ROOT / "docs" / "research" / "missions-fig3.md").write_text(text)
    from permqn.evaluation.plotting import budget_curves

    budget_curves(res, args.budgets, ("energy-aware (Eqs 8-10)", "constant"), ROOT / "docs" / "research" / "missions-fig3.png")
    print(text)


if __name__ == "__main__":
    main()
