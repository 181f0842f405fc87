"""Regenerate the results table of README.md (between the ``results:begin`` / ``results:end`` markers).

    python scripts/update_readme.py            # reuse docs/eval/*.json where they are current
    python scripts/update_readme.py --rerun    # rerun every evaluation (about 30 min on 2 cores)

Every number comes from an eval.py JSON cached in docs/eval/ (seed 0). A cached file is reused only
when it was written for the same number of episodes and for the very policy: a shipped model's
checkpoint file, or a planner's source files (their SHA-256 is stored beside the results);
otherwise the evaluation is rerun with the command the README shows. Nothing in the table is typed
in by hand.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common.names import MODEL_DIR  # noqa: E402

#: The shipped maps of the comparison (the 256 x 256 one has its own columns).
MAPS = ["empty-32-32", "random-32-32-10", "random-32-32-20", "empty-64-64", "random-64-64-20", "lak307d"]
BIG = "Berlin_1_256"
#: Rows of the table: the shipped learned explorers, then the planners, then the privileged reference.
POLICIES = ["cnn-default", "window-es", "cnn-guided", "cnn-dqn", "warnsdorff", "boustrophedon", "frontier",
            "known-map"]
#: The source files that decide a planner's moves: a cached evaluation is reused only for the same code.
PLANNER_SOURCES = {
    "known-map": ["permqn/planners/reference.py", "permqn/planners/tour.py", "permqn/planners/classical.py"],
    "warnsdorff": ["permqn/planners/classical.py"],
    "boustrophedon": ["permqn/planners/classical.py"],
    "frontier": ["permqn/planners/classical.py"],
}
#: The anchors of the gap column: the best classical planner and the known-map optimum.
PLANNER, OPTIMUM = "warnsdorff", "known-map"
#: Episodes per map on the shipped maps (the same for every policy), and on BIG.
EPISODES, BIG_EPISODES = 3, 1
EVAL_DIR = ROOT / "docs" / "eval"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
RERUN = "--rerun" in sys.argv


def model_file(policy: str) -> Path | None:
    """The shipped checkpoint of a model name (None for a planner)."""
    path = MODEL_DIR / f"{policy}.pt"
    return path if path.is_file() else None


def policy_digest(policy: str) -> str:
    """SHA-256 of a shipped model's file, or of a planner's source files: a cached evaluation is
    reused only for the very checkpoint or code it was run with."""
    path = model_file(policy)
    files = [path] if path is not None else [ROOT / f for f in PLANNER_SOURCES[policy]]
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.read_bytes())
    return digest.hexdigest()


def run_eval(policy: str, map_name: str, episodes: int) -> dict:
    """eval.py's ``per_map`` entry for ``policy`` on one shipped map, cached in docs/eval/."""
    from permqn.common.checkpoint import write_json

    digest = policy_digest(policy)
    out = EVAL_DIR / f"{policy}__{map_name}.json"
    cached = json.loads(out.read_text()) if out.is_file() else None
    stale = cached is None or cached.get("episodes") != episodes or cached.get("policy_sha256") != digest
    if RERUN or stale:
        print(f"evaluating {policy} on {map_name} ({episodes} episodes)", file=sys.stderr)
        EVAL_DIR.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "eval.py", "--policy", policy, "--maps", f"permqn/data/maps/{map_name}.map",
               "--episodes", str(episodes), "--seed", "0", "--json", str(out)]
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        write_json(out, {**json.loads(out.read_text()), "policy_sha256": digest})
        cached = json.loads(out.read_text())
    return cached["per_map"][0]


def fmt(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def mean(rows: list, key: str) -> float:
    return sum(r[key] for r in rows) / len(rows)


def table() -> str:
    """The README's results block: one row per policy, then the simple lower bound (a property of the
    maps and the seeded bases, the same for every policy: read off the known-map evaluations)."""
    results = {p: ([run_eval(p, m, EPISODES) for m in MAPS], run_eval(p, BIG, BIG_EPISODES)) for p in POLICIES}
    planner, optimum = mean(results[PLANNER][0], "steps_ratio"), mean(results[OPTIMUM][0], "steps_ratio")
    rows, low = [], []
    for policy, (per_map, big) in results.items():
        ratio = mean(per_map, "steps_ratio")
        gap = (planner - ratio) / (planner - optimum)
        low += [f"{policy} on {r['map']}: {fmt(r['coverage'])}" for r in per_map + [big] if r["coverage"] < 1.0]
        rows.append(f"| `{policy}` | {fmt(ratio)} | {gap:.0%} | {fmt(big['steps_ratio'])} | {big['wall_s']:.0f} |")
    per_map, big = results[OPTIMUM]
    rows.append(f"| simple lower bound | {fmt(mean(per_map, 'steps_ratio_lower_bound'))} | | "
                f"{fmt(big['steps_ratio_lower_bound'])} | |")
    lines = [f"| policy | steps_ratio, shipped maps (mean) | share of {PLANNER}'s gap to {OPTIMUM} closed "
             "| steps_ratio, Berlin_1_256 | wall s, Berlin_1_256 |",
             "| --- | ---: | ---: | ---: | ---: |", *rows, ""]
    lines.append("Coverage below 1.000: " + "; ".join(low) + "." if low else
                 "Every policy covers every coverable cell of every map (coverage 1.000).")
    lines += ["", f"Shipped maps: {', '.join(MAPS)} ({EPISODES} episodes each); {BIG}: 256×256, one episode. "
              "Seed 0, the same seeded bases and energy budget (3 × n_free) for every policy; wall time as eval.py "
              f"measured the episode (CPU). `{OPTIMUM}` sees the true map and walks a near-optimal tour of it "
              "(a reference, not a competitor); on Berlin_1_256 (more cells than the tour solver takes) it walks "
              "the greedy nearest-unvisited tour instead. The simple lower bound is n_free − 1 plus one revisit "
              "per dead end beyond two (`steps_ratio_lower_bound` in eval.py's JSON). Regenerate with "
              "`python scripts/update_readme.py` (from the cached evaluations in `docs/eval/`)."]
    return "\n".join(lines)


def replace_block(text: str, begin: str, end: str, body: str) -> str:
    head, rest = text.split(begin)
    _, tail = rest.split(end)
    return head + begin + "\n" + body.rstrip("\n") + "\n" + end + tail


def main() -> None:
    readme = ROOT / "README.md"
    readme.write_text(replace_block(readme.read_text(), BEGIN, END, table()))
    print("README.md results updated")


if __name__ == "__main__":
    main()
