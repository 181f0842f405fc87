"""Ablations of the neural agent at one small, equal training budget, 3 seeds, real maps.

    python bench/ablation_dqn.py [--frames 15000] [--seeds 0 1 2] [--jobs 2] [--no-write]
        [--config configs/dqn.yaml] [--recipe]

``--recipe`` keeps the config's own settings (robots, batch, replay, schedules) and changes only the
number of frames and the evaluation: the paper's components measured with the recipe that ships,
at its own budget, instead of the small shrunk one.

Variants (everything else is configs/dqn.yaml, shrunk to the same small budget for all):

* ``uniform``       -- the shipped default: uniform replay, memory on, the paper's reward terms;
* ``td``            -- |TD error| priority (torchrl PrioritizedSampler, or its documented fallback);
* ``perm``          -- the paper's Eq 11 priority (PERMPrioritySampler + Algorithm 2's writer, via
                       make_perm_replay_buffer);
* ``memory_off``    -- trajectory memory / recall module switched off;
* ``plain_reward``  -- +1 per new cell, -0.05 per action (no decay, no energy terms, no revisit
                       penalty), instead of the paper's terms (the guide shaping, ours, stays on);
* ``shaping_off``   -- no distance-to-target shaping (``reward.guide_shaping=0``), guide channel kept;
* ``guide_off``     -- neither the guide channel nor the shaping (the observation of the first
                       shipped model); its loop breaker draws random moves (no guide to follow).

Each run trains in-process (``permqn.learners.dqn.train``) and is evaluated greedily on shipped
MovingAI maps never seen in training. Rewrites the "ablation" block of the ``## Neural`` section
of docs/research/results.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from multiprocessing import get_context
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

MAPS = ["random-32-32-20.map", "empty-32-32.map"]
PLAIN = ["reward.coverage_modulation=literal", "reward.decay_factor=1.0", "reward.energy_aware=false",
         "reward.constant_weights=[1.0, 0.0, 0.05]", "reward.path_k=1000000000.0", "reward.energy_mode=delta",
         "reward.revisit_penalty=0.0", "reward.bump_penalty=0.05"]
VARIANTS = {
    "uniform": ["replay.sampler=uniform"],
    "td": ["replay.sampler=td"],
    "perm": ["replay.sampler=perm"],
    "memory_off": ["memory.enabled=false"],
    "plain_reward": PLAIN,
    "shaping_off": ["reward.guide_shaping=0.0"],
    "guide_off": ["env.obs_guide=false", "reward.guide_shaping=0.0", "dqn.eval_breaker=random"],
}


def _eval_at_end(frames: int, maps: list) -> list:
    """Train ``frames`` frames without periodic evaluations or checkpoints, then evaluate the final
    weights greedily on ``maps`` (one episode each)."""
    return [f"train.total_frames={frames}", "train.eval_every=0", "train.checkpoint_every=0", "train.eval_episodes=1",
            "dqn.eval_random=[]", "train.eval_maps=[" + ", ".join(str(ROOT / "permqn/data/maps" / m) for m in maps) + "]",
            "logging.progress=false", "dqn.threads=1", "train.keep_best=false"]


def budget(frames: int, maps: list = MAPS, recipe: bool = False) -> list:
    """The same budget for every variant: with ``recipe`` the config's own settings for ``frames``
    frames, else a small shrunk one (ours; sized for a shared 2-core CPU). The final weights are
    evaluated on ``maps``."""
    shrunk = [] if recipe else [
        "env.random_height=[12, 28]", "env.random_width=[12, 28]", "env.batch_size=8",
        "dqn.frames_per_batch=128", "dqn.updates_per_batch=4", "dqn.replay_ratio=0", "dqn.lr_end=null",
        "dqn.warmup_frames=2000", f"dqn.eps_frames={int(frames * 0.6)}", "replay.capacity=20000",
    ]
    return shrunk + _eval_at_end(frames, maps)


def run_one(job: tuple) -> dict:
    import torch

    torch.set_num_threads(1)
    from permqn.learners import dqn
    from permqn.common.config import load_config
    from permqn.common.logging import RunLogger

    variant, seed, frames, maps, config, recipe = job
    cfg = load_config(config, budget(frames, maps, recipe) + VARIANTS[variant] + [f"seed={seed}"])
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = dqn.train(cfg, Path(tmp), RunLogger(Path(tmp), "abl", enabled=False))
    agg = res["aggregate"]
    return {"variant": variant, "seed": seed, "coverage": agg["coverage"], "steps_ratio": agg["steps_ratio"],
            "success": agg["success"], "wall_s": time.perf_counter() - t0}


def fmt(vals: list) -> str:
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    sd = statistics.pstdev(vals) if len(vals) > 1 else 0.0
    return f"{statistics.mean(vals):.3f} ± {sd:.3f}"


def model_table(model_json: Path, frontier_json: Path, note: str = "") -> str:
    """The shipped model's eval.py JSON next to frontier's, per map (a Markdown block)."""
    model = json.loads(Path(model_json).read_text())
    front = {r["map"]: r for r in json.loads(Path(frontier_json).read_text())["per_map"]}
    lines = [
        "### The shipped model on real maps (permqn/data/models/cnn-dqn.pt vs frontier)",
        "",
        "`python eval.py --policy permqn/data/models/cnn-dqn.pt --maps permqn/data/maps --episodes 2 --seed 0 "
        "--json out.json` and the same with `--policy frontier`; energy budget 3 x n_free; none of these maps "
        "was seen in training. Means over the 2 episodes.",
        "",
        "| map | n_free | coverage | steps_ratio | frontier coverage | frontier steps_ratio | target met |",
        "| --- | ---: | ---: | ---: | ---: | ---: | :---: |",
    ]
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in model["per_map"]:
        fr = front.get(r["map"], {})
        big = r["n_free"] > 10000
        ok = "n/a (256x256)" if big else ("yes" if r["coverage"] >= 0.95 and r["steps_ratio"] <= 2.0 else "no")
        lines.append(f"| {r['map']} | {int(r['n_free'])} | {f(r['coverage'])} | {f(r['steps_ratio'])} | "
                     f"{f(fr.get('coverage'))} | {f(fr.get('steps_ratio'))} | {ok} |")
    small = [r for r in model["per_map"] if r["n_free"] <= 10000]
    if small:
        cov = statistics.mean(r["coverage"] for r in small)
        sr = statistics.mean(r["steps_ratio"] for r in small)
        fs = [front[r["map"]] for r in small if r["map"] in front]
        fcov = statistics.mean(x["coverage"] for x in fs) if fs else None
        fsr = statistics.mean(x["steps_ratio"] for x in fs) if fs else None
        lines.append(f"| **mean, maps up to 84x84** | | **{cov:.3f}** | **{sr:.3f}** | {f(fcov)} | {f(fsr)} | "
                     f"{'yes' if cov >= 0.95 and sr <= 2.0 else 'no'} |")
    if note:
        lines += ["", note]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model-table", nargs=2, type=Path, metavar=("MODEL_JSON", "FRONTIER_JSON"),
                   help="only rewrite the shipped-model block from two eval.py JSON files")
    p.add_argument("--note", default="", help="text under the model table")
    p.add_argument("--frames", type=int, default=12000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    p.add_argument("--maps", nargs="+", default=MAPS, help="shipped map files (names) to evaluate on")
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "dqn.yaml", help="the recipe the variants change")
    p.add_argument("--recipe", action="store_true",
                   help="keep the config's own robots, batch, replay and schedules (only the frames and the evaluation change)")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--from-json", type=Path, default=None,
                   help="only re-render the table from a saved bench/ablation_dqn.json (same other flags)")
    args = p.parse_args(argv)
    if args.from_json:
        data = json.loads(args.from_json.read_text())
        rows = data["rows"] if isinstance(data, dict) else data
        wall = data["wall_s"] if isinstance(data, dict) else sum(r["wall_s"] for r in rows) / max(1, args.jobs)
        write_table(rows, wall, args)
        return
    if args.model_table:
        from train_throughput import publish

        publish("model", model_table(*args.model_table, note=args.note), write=not args.no_write)
        return
    jobs = [(v, s, args.frames, args.maps, str(args.config), args.recipe) for v in args.variants for s in args.seeds]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with get_context("spawn").Pool(args.jobs) as pool:
            rows = []
            for r in pool.imap(run_one, jobs, chunksize=1):
                rows.append(r)
                print(f"{r['variant']} seed {r['seed']}: coverage {r['coverage']:.3f}, steps_ratio "
                      f"{r['steps_ratio']:.3f} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    else:
        rows = []
        for j in jobs:
            rows.append(run_one(j))
            r = rows[-1]
            print(f"{r['variant']} seed {r['seed']}: coverage {r['coverage']:.3f}, steps_ratio "
                  f"{r['steps_ratio']:.3f} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    if not args.no_write:
        out = ROOT / "bench" / ("ablation_dqn_recipe.json" if args.recipe else "ablation_dqn.json")
        out.write_text(json.dumps({"rows": rows, "wall_s": wall, "config": str(args.config), "frames": args.frames}, indent=2))
    write_table(rows, wall, args)


def separated(rows: list, variant: str, base: str, key: str) -> bool:
    """Whether ``variant``'s mean ``key`` differs from ``base``'s by more than their two stds together."""
    a = [r[key] for r in rows if r["variant"] == variant and r[key] is not None]
    b = [r[key] for r in rows if r["variant"] == base and r[key] is not None]
    if not a or not b:
        return False
    sd = (statistics.pstdev(a) if len(a) > 1 else 0.0) + (statistics.pstdev(b) if len(b) > 1 else 0.0)
    return abs(statistics.mean(a) - statistics.mean(b)) > sd


def _ratio(r: float) -> str:
    inv = 1.0 / r
    return f"1/{round(inv)}" if abs(inv - round(inv)) < 1e-6 else f"{r:.4g}"


def write_table(rows: list, wall: float, args) -> None:
    """Render the ablation block of docs/research/results.md from the run rows (also used by --from-json)."""
    from permqn.common.config import load_config

    cfg = load_config(args.config)
    rel = Path(args.config).resolve().relative_to(ROOT) if Path(args.config).resolve().is_relative_to(ROOT) else args.config
    if args.recipe:
        d = cfg.dqn
        ratio = d.replay_ratio if d.replay_ratio > 0 else d.updates_per_batch / d.frames_per_batch
        how = (f"`{rel}` as it is ({cfg.env.batch_size} robots, {d.frames_per_batch} frames per batch, "
               f"{_ratio(ratio)} updates of {cfg.replay.batch_size} per frame, learning rate {d.lr:g}"
               + (f" falling linearly to {d.lr_end:g}" if d.lr_end is not None else "") + "), the final weights")
        title = "### Ablations (the shipped recipe at its budget, 3 seeds, real maps)"
        cmd_extra = f" --config {rel} --recipe"
    else:
        how = f"`{rel}` shrunk (8 robots, generated maps 12-28, 4 updates of 128 per 128 frames)"
        title = "### Ablations (equal small budget, 3 seeds, real maps)"
        cmd_extra = "" if str(rel) == "configs/dqn.yaml" else f" --config {rel}"
    lines = [
        title,
        "",
        f"`python bench/ablation_dqn.py --frames {args.frames} --jobs {args.jobs} --maps {' '.join(args.maps)}{cmd_extra}`: each variant trained for "
        f"{args.frames:,} env frames with {how}, seeds "
        f"{' '.join(map(str, args.seeds))}, then evaluated greedily (1 episode per map, energy budget "
        f"3 x n_free) on {', '.join(m[:-4] for m in args.maps)} (never seen in training). Mean ± std over seeds of "
        f"the per-seed mean over maps. Total wall {wall / 60:.1f} min.",
        "",
        "| variant | coverage | steps_ratio | success | wall per run (s) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for v in args.variants:
        rs = [r for r in rows if r["variant"] == v]
        lines.append(f"| {v} | {fmt([r['coverage'] for r in rs])} | {fmt([r['steps_ratio'] for r in rs])} | "
                     f"{fmt([r['success'] for r in rs])} | {statistics.mean(r['wall_s'] for r in rs):.0f} |")
    full = cfg.train.total_frames
    base = "uniform"
    sep = [f"{v} ({', '.join(k for k in ('coverage', 'steps_ratio') if separated(rows, v, base, k))})"
           for v in args.variants if v != base and any(separated(rows, v, base, k) for k in ("coverage", "steps_ratio"))]
    lines += ["", f"This budget is {100 * args.frames / full:.1f}% of the shipped run's ({full:,} frames). "
              f"Variants whose mean differs from `{base}` (the shipped setting) by more than the two standard "
              "deviations together: " + (", ".join(sep) if sep else "none") + "; the other differences are "
              "within the seed-to-seed spread."]
    from train_throughput import publish

    publish("ablation_recipe" if args.recipe else "ablation", "\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
