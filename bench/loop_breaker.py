"""The shipped model's loop breaker, measured: pure greedy vs random vs guide moves on stagnation.

    python bench/loop_breaker.py [--model permqn/data/models/cnn-dqn.pt] [--episodes 2] [--seed 0] [--no-write]

The evaluated neural policy is the greedy Q-network followed by a loop breaker
(``permqn.learners.dqn.StagnationEpsilon``): only while the robot stagnates (no new cell for
``memory.window`` steps, or a transition repeated more than ``memory.repeat_limit`` times), with
probability ``dqn.eval_epsilon`` it replaces the network's action. This script runs the shipped
weights on the shipped MovingAI maps up to 84x84 (never seen in training) with three settings of
that breaker, everything else equal:

* ``greedy``       -- ``eval_epsilon = 0``: the network alone;
* ``random``       -- a random move (not into a known obstacle), the first shipped model's breaker;
* ``guide``        -- a move of the ``guide`` channel (the shipped setting, ``dqn.eval_breaker``).

and reports coverage, steps_ratio and ``override share`` = the fraction of all steps whose action
the breaker replaced (the rest are the network's). Rewrites the ``loop_breaker`` block of the
``## Neural`` section of docs/research/results.md.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

MAPS = ["empty-32-32", "random-32-32-10", "random-32-32-20", "empty-64-64", "random-64-64-20", "lak307d"]
SETTINGS = {"greedy": (0.0, "random"), "random": (None, "random"), "guide": (None, "guide")}


def run_setting(ckpt: dict, eps: float | None, breaker: str, maps: list, episodes: int, seed: int) -> dict:
    from permqn.learners import dqn
    from permqn.evaluation.episodes import evaluate_maps

    c = copy.deepcopy(ckpt)
    if eps is not None:
        c["config"]["dqn"]["eval_epsilon"] = eps
    c["config"]["dqn"]["eval_breaker"] = breaker
    env_kwargs, make = dqn.policy_from_checkpoint(c, Path("checkpoint"))
    breakers: list = []

    def make_policy(env):
        policy = make(env)
        breakers.extend(m for m in policy.modules() if isinstance(m, dqn.StagnationEpsilon))
        return policy

    rows = []
    for m in maps:
        breakers.clear()
        t0 = time.perf_counter()
        res, _ = evaluate_maps(make_policy, [ROOT / "permqn/data/maps" / f"{m}.map"], episodes=episodes, seed=seed,
                               env_kwargs=env_kwargs)
        r = res["per_map"][0]
        overrides = sum(b.overrides for b in breakers)
        rows.append({"map": m, "coverage": r["coverage"], "steps_ratio": r["steps_ratio"],
                     "override_share": overrides / max(1.0, r["steps"] * episodes), "wall_s": time.perf_counter() - t0})
    return {"rows": rows}


def main(argv=None) -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=ROOT / "permqn/data/models/cnn-dqn.pt")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--maps", nargs="+", default=MAPS)
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ckpt = torch.load(args.model, map_location="cpu", weights_only=True)
    shipped_eps = float(ckpt["config"]["dqn"]["eval_epsilon"])
    t0 = time.perf_counter()
    results = {}
    for name, (eps, breaker) in SETTINGS.items():
        results[name] = run_setting(ckpt, eps, breaker, args.maps, args.episodes, args.seed)
        print(f"{name}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    model = args.model.relative_to(ROOT) if args.model.is_relative_to(ROOT) else args.model
    lines = [
        "### The loop breaker of the evaluated policy",
        "",
        f"`python bench/loop_breaker.py --episodes {args.episodes} --seed {args.seed}`: `{model}` on the shipped maps "
        f"(eval.py's setting: energy budget 3 x n_free, seeded bases, {args.episodes} episodes per map), with the "
        f"loop breaker off (`greedy`), drawing a random move (`random`, probability {shipped_eps:g} while "
        "stagnating) or a guide move (`guide`, the same probability; the shipped setting). `override` = share of "
        f"all steps whose action the breaker replaced. Wall {(time.perf_counter() - t0) / 60:.1f} min.",
        "",
        "| map | " + " | ".join(f"{n} coverage | {n} steps_ratio | {n} override" for n in SETTINGS) + " |",
        "| --- |" + " ---: | ---: | ---: |" * len(SETTINGS),
    ]
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for i, m in enumerate(args.maps):
        cells = []
        for n in SETTINGS:
            r = results[n]["rows"][i]
            cells += [f(r["coverage"]), f(r["steps_ratio"]), f"{100 * r['override_share']:.1f}%"]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    cells = []
    for n in SETTINGS:
        rs = results[n]["rows"]
        cells += [f"**{statistics.mean(r['coverage'] for r in rs):.3f}**",
                  f"**{statistics.mean(r['steps_ratio'] for r in rs):.3f}**",
                  f"{100 * statistics.mean(r['override_share'] for r in rs):.1f}%"]
    lines.append("| **mean** | " + " | ".join(cells) + " |")
    from train_throughput import publish

    publish("loop_breaker", "\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
