"""Compare DQN checkpoints on the held-out generated maps of a config's model selection.

    python scripts/mission_heldout.py permqn/data/models/cnn-mission.pt runs/mission4/best.pt
    python scripts/mission_heldout.py A.pt B.pt --random 64 64 0.2 4 84 84 0.2 2

Every checkpoint runs the evaluation of ``permqn.learners.dqn.evaluate`` (the periodic evaluation of
training, the one ``train.keep_best`` selects on) with the *same* settings, read from ``--config``
(default ``configs/dqn-mission.yaml``): its seed (or ``--seed``: another held-out set), ``dqn.eval_random`` (or ``--random``),
``dqn.eval_missions``, ``dqn.eval_epsilon`` / ``eval_breaker`` and ``train.eval_episodes``. The
maps are generated with seeds ``seed + 10_000 + i``, disjoint from the training maps; the shipped
maps of ``permqn/data/maps`` are never used here (docs/research/missions.md: model selection is never on
them). Prints one line per checkpoint and mission and the selection score
(:func:`permqn.learners.dqn.selection_score`) over all of them; ``--json`` writes the results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common.checkpoint import read_checkpoint  # noqa: E402
from permqn.learners import dqn  # noqa: E402
from permqn.common.config import load_config  # noqa: E402
from permqn.evaluation.metrics import combine  # noqa: E402

KEYS = ("coverage", "returned", "stranded", "charges", "steps", "steps_ratio")


def evaluate_checkpoint(path: Path, ref, random_maps=None, seed=None, eval_missions=None) -> dict:
    """The held-out evaluation of checkpoint ``path`` with the evaluation settings of config ``ref``."""
    ckpt = read_checkpoint(path)
    cfg = dqn.checkpoint_config(ckpt, path)
    d = ref.dqn
    cfg = dataclasses.replace(
        cfg, seed=ref.seed if seed is None else int(seed),
        dqn=dataclasses.replace(cfg.dqn, eval_random=random_maps if random_maps is not None else d.eval_random,
                                eval_missions=eval_missions if eval_missions is not None else d.eval_missions,
                                eval_epsilon=d.eval_epsilon,
                                eval_breaker=d.eval_breaker),
        train=dataclasses.replace(cfg.train, eval_episodes=ref.train.eval_episodes, eval_maps=[]),
    )
    qnet = dqn.qnet_from_checkpoint(cfg, ckpt, path, int(ckpt["in_channels"]), ckpt["channel_names"])
    res, _ = dqn.evaluate(cfg, qnet, None, cfg.seed)
    missions = {}
    for row in res["per_map"]:
        missions.setdefault(row["map"].split("/")[0], []).append(row)
    out = {"checkpoint": str(path), "frames": int(ckpt.get("frames", 0)),
           "score": dqn.selection_score(res["aggregate"]),
           "missions": {m: {k: combine(rows).get(k) for k in KEYS} for m, rows in missions.items()},
           "per_map": res["per_map"]}
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "dqn-mission.yaml",
                   help="the evaluation settings (seed, dqn.eval_random, dqn.eval_missions, ...)")
    p.add_argument("--random", nargs="*", type=float, default=None,
                   help="held-out maps instead of dqn.eval_random: H W density count, repeated")
    p.add_argument("--seed", type=int, default=None,
                   help="maps of another seed (seed + 10_000 + i) than the config's, for a second held-out set")
    p.add_argument("--missions", nargs="*", type=float, default=None,
                   help="missions instead of dqn.eval_missions: budget_factor charges, repeated (0 = return_to_base)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ref = load_config(args.config)
    random_maps = None
    if args.random is not None:
        if len(args.random) % 4:
            p.error("--random takes H W density count, repeated")
        r = args.random
        random_maps = [[int(r[i]), int(r[i + 1]), float(r[i + 2]), int(r[i + 3])] for i in range(0, len(r), 4)]
    eval_missions = None
    if args.missions is not None:
        if len(args.missions) % 2:
            p.error("--missions takes budget_factor charges, repeated")
        m = args.missions
        eval_missions = [[float(m[i]), int(m[i + 1])] for i in range(0, len(m), 2)]
    results = []
    for path in args.checkpoints:
        t0 = time.perf_counter()
        out = evaluate_checkpoint(path, ref, random_maps, args.seed, eval_missions)
        results.append(out)
        print(f"{path} ({out['frames']:,} frames): score {out['score']:.3f} ({time.perf_counter() - t0:.0f} s)")
        for m, agg in out["missions"].items():
            print("  " + m + ": " + ", ".join(f"{k} {agg[k]:.3f}" for k in KEYS if agg.get(k) is not None))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
