"""Ablation of tabular PERM-QN: which component buys what, and the energy study.

    python bench/ablation_tabular.py [--seeds 5] [--workers 2] [--out docs/research/results.md]

For both shipped tabular configs (``configs/tabular.yaml``, paper fidelity, and
``configs/tabular-plus.yaml``, ours) it trains five variants -- plain Q-learning (no replay, no
memory, constant reward weights), +PER, +memory, +energy weights (Eqs 8-10), full PERM-QN (all
three) -- on two 16x16 maps (one generated random map and the top-left 16x16 crop of
``permqn/data/maps/random-32-32-20.map``, both saved as ``.npy`` under the output directory), with
several seeds, and reports the greedy evaluation of ``metrics.json`` (coverage, steps_ratio, t99),
the episode at which the periodic greedy evaluation first covered 99 % and the training wall time,
mean +- std over seeds. Then the energy study: tight budget (``budget_factor 1.5``,
``return_to_base``), energy-aware weights vs constant weights, does the robot come home more often?
Learning curves (greedy coverage vs episodes) go to ``docs/research/tabular-*.png``.

The runs are SHORTER than the configs' own (few episodes, see ``SHORT``) so that the whole
ablation takes about 12 minutes on a 2-core machine; the overrides are written into the report.
The script writes the ``## Tabular`` section of ``docs/research/results.md`` itself (replacing only that
section, keeping any other section).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import format_info, machine_info  # noqa: E402

VARIANTS = {
    "plain Q": ["replay.enabled=false", "memory.enabled=false", "reward.energy_aware=false"],
    "+PER": ["replay.enabled=true", "memory.enabled=false", "reward.energy_aware=false"],
    "+memory": ["replay.enabled=false", "memory.enabled=true", "reward.energy_aware=false"],
    "+energy weights": ["replay.enabled=false", "memory.enabled=false", "reward.energy_aware=true"],
    "full PERM-QN": ["replay.enabled=true", "memory.enabled=true", "reward.energy_aware=true"],
}
#: Per config: the shortened run of the ablation (ours, to fit the time budget).
SHORT = {
    "tabular": ["train.episodes=8", "tabular.robots=4", "tabular.epsilon_decay=0.5", "train.eval_every=4",
                "env.budget_factor=2.0"],
    "tabular-plus": ["train.episodes=32", "tabular.robots=16", "train.eval_every=16", "env.budget_factor=2.0"],
}
ENERGY = ["env.budget_factor=1.5", "env.return_to_base=true", "tabular.battery_bins=4"]
COLS = ("coverage", "steps_ratio", "t99", "first_99", "wall_s")


def make_maps(out: Path) -> dict:
    """The two evaluation maps as ``.npy`` files: a generated 16x16 map and a real-map crop."""
    import torch

    from permqn.common import maps as maps_lib

    out.mkdir(parents=True, exist_ok=True)
    rnd = maps_lib.RandomMaps(16, 16, 0.2).sample(1, torch.Generator().manual_seed(0))[0].numpy().astype(bool)
    real = np.asarray(maps_lib.load_map(ROOT / "permqn/data/maps/random-32-32-20.map"), dtype=bool)[:16, :16]
    paths = {"random 16x16": out / "random16.npy", "random-32-32-20 crop": out / "crop16.npy"}
    np.save(paths["random 16x16"], rnd)
    np.save(paths["random-32-32-20 crop"], real)
    return {k: str(v) for k, v in paths.items()}


def run_one(job: tuple) -> dict:
    """One training run in this process; returns the numbers the report needs."""
    import torch

    from permqn.learners.tabular import train
    from permqn.common.config import load_config
    from permqn.common.logging import RunLogger

    key, config, overrides = job
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / f"{config}.yaml",
                      overrides + ["logging.progress=false", "logging.tensorboard=false"])
    run_dir = Path(tempfile.mkdtemp(prefix="abl_"))
    t0 = time.perf_counter()
    m = train(cfg, run_dir, RunLogger(run_dir, "abl", enabled=False))
    wall = time.perf_counter() - t0
    a, tr = m["aggregate"], m["training"]
    f99 = tr["first_99_episode"]
    return {"key": key, "coverage": a["coverage"], "steps_ratio": a["steps_ratio"],
            "t99": a["t99"] if a["t99"] is not None and a["t99"] >= 0 else float("nan"),
            "first_99": float("nan") if f99 is None else f99, "wall_s": wall,
            "returned": a["returned"], "success": a["success"], "curve": tr["eval_history"]}


def fmt(values: list) -> str:
    v = np.asarray(values, dtype=float)
    ok = v[~np.isnan(v)]
    if len(ok) == 0:
        return "never"
    s = f"{ok.mean():.3g} ± {ok.std():.2g}"
    return s if len(ok) == len(v) else f"{s} ({len(ok)}/{len(v)})"


def curves_png(results: dict, config: str, map_name: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for variant in VARIANTS:
        runs = results.get((config, map_name, variant), [])
        if not runs or not runs[0]["curve"]:
            continue
        xs = [e[0] for e in runs[0]["curve"]]
        ys = np.array([[e[1] for e in r["curve"]] for r in runs])
        ax.plot(xs, ys.mean(0), marker="o", label=variant)
        ax.fill_between(xs, ys.mean(0) - ys.std(0), ys.mean(0) + ys.std(0), alpha=0.15)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("greedy coverage")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{config} on {map_name} (mean ± std over seeds)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_section(out: Path, section: str) -> None:
    """Replace (or append) the ``## Tabular`` section of ``out``, keeping every other section."""
    text = out.read_text() if out.is_file() else "# Results\n"
    lines = text.splitlines()
    start = next((i for i, l in enumerate(lines) if l.strip() == "## Tabular"), None)
    if start is None:
        new = text.rstrip("\n") + "\n\n" + section
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        new = "\n".join(lines[:start] + section.rstrip("\n").splitlines() + [""] + lines[end:])
    out.write_text(new.rstrip("\n") + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "research" / "results.md")
    p.add_argument("--work-dir", type=Path, default=ROOT / "runs" / "ablation_tabular")
    p.add_argument("--configs", nargs="*", default=list(SHORT))
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    maps = make_maps(args.work_dir / "maps")
    jobs = []
    for config in args.configs:
        for map_name, map_path in maps.items():
            for variant, over in VARIANTS.items():
                for seed in range(args.seeds):
                    o = SHORT[config] + over + [f"env.map={map_path}", f"seed={seed}"]
                    jobs.append(((config, map_name, variant), config, o))
    energy_map = maps["random 16x16"]
    for label, aware in (("energy-aware (Eqs 8-10)", "true"), ("constant weights", "false")):
        for seed in range(args.seeds):
            o = SHORT["tabular-plus"] + ENERGY + [f"reward.energy_aware={aware}", f"env.map={energy_map}",
                                                  f"seed={seed}"]
            jobs.append((("energy", label), "tabular-plus", o))
    with mp.get_context("spawn").Pool(args.workers) as pool:
        done = pool.map(run_one, jobs, chunksize=1)
    results: dict = {}
    for r in done:
        results.setdefault(r["key"], []).append(r)
    total = time.perf_counter() - t_start

    md = ["## Tabular", "",
          "Written by `bench/ablation_tabular.py` (do not edit by hand). Command:", "",
          "    " + " ".join(["python", "bench/ablation_tabular.py", *(argv if argv is not None else sys.argv[1:])]),
          "", "Machine:", "", "```", format_info(machine_info()), "```", "",
          f"Total wall time {total / 60:.1f} min, {len(jobs)} runs, {args.workers} worker processes "
          f"(the machine was shared with other jobs, so wall times are only comparable within this table).",
          "",
          "Runs are shortened versions of the shipped configs (overrides per config below) so that the whole "
          "ablation fits in about 12 minutes; the full-length `configs/tabular-plus.yaml` result is in "
          "docs/research/tabular.md. Each run trains on ONE fixed map from its fixed base (a Q-table is tied to one "
          "map) and is evaluated greedily on that map (the run's `metrics.json`). `first_99` is the number of "
          "training episodes after which the periodic greedy evaluation first covered >= 99 % (\"never\" = not "
          "within the run; `(k/n)` = only k of n seeds got there, mean over those). `t99` is the step at which "
          "the evaluation episode reached 99 % coverage (same convention). Mean ± std over seeds "
          f"0..{args.seeds - 1}.", "",
          "Variants: plain Q = no replay, no memory, constant reward weights `reward.constant_weights`; "
          "+PER = plain + prioritized replay (Algorithm 2, Eqs 11-14); +memory = plain + trajectory memory and "
          "recall (Algorithm 3, Eqs 15-16); +energy weights = plain + the battery-dependent weights of Eqs 8-10; "
          "full PERM-QN = all three.", ""]
    for config in args.configs:
        md += [f"### {config}", "", f"`configs/{config}.yaml` + `{' '.join(SHORT[config])}`", ""]
        for map_name in maps:
            md += [f"**{map_name}**", "", "| variant | coverage | steps_ratio | t99 | first_99 (episodes) | wall (s) |",
                   "|---|---|---|---|---|---|"]
            for variant in VARIANTS:
                runs = results.get((config, map_name, variant), [])
                md.append(f"| {variant} | " + " | ".join(fmt([r[c] for r in runs]) for c in COLS) + " |")
            png = ROOT / "docs" / "research" / f"tabular-{config}-{'random' if map_name.startswith('random 16') else 'crop'}.png"
            curves_png(results, config, map_name, png)
            md += ["", f"![learning curves]({png.name})", ""]
    md += ["### Energy study", "",
           f"`configs/tabular-plus.yaml` + `{' '.join(SHORT['tabular-plus'] + ENERGY)}`, full PERM-QN "
           "(replay + memory) on the random 16x16 map, tight budget (1.5 x free cells) and the episode only "
           "succeeds back at the base. `returned` = fraction of evaluation episodes that ended at the base; "
           "`success` = returned with full coverage (docs/spec.md#metrics).", "",
           "| reward weights | returned | success | coverage | steps_ratio |", "|---|---|---|---|---|"]
    for label in ("energy-aware (Eqs 8-10)", "constant weights"):
        runs = results.get(("energy", label), [])
        md.append(f"| {label} | " + " | ".join(fmt([r[c] for r in runs])
                                                for c in ("returned", "success", "coverage", "steps_ratio")) + " |")
    md.append("")
    write_section(args.out, "\n".join(md))
    (args.work_dir / "results.json").write_text(json.dumps(
        {" / ".join(k): v for k, v in results.items()}, indent=1, default=float))
    print(f"wrote {args.out} ({total / 60:.1f} min)")


if __name__ == "__main__":
    main()
