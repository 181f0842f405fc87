"""Score policies on the generated model-selection sets (docs/research/neural.md).

    python scripts/selection_sets.py POLICY [POLICY ...] [--sets iid rooms]

Model selection never uses the maps a results table reports: checkpoints are chosen on these
generated sets, three of independent obstacle cells and three of floor plans (docs/maps.md), each
``eval.py --random H W DENSITY COUNT [--random-style rooms] --seed S --episodes 2`` (energy budget
3 x n_free). Prints one markdown row per policy: the mean steps_ratio of each set, the mean of each
family and of all; a set whose coverage is below 1 shows it as ``cov=...``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.cli import eval as eval_cli  # noqa: E402
from permqn.common.errors import cli_errors  # noqa: E402

#: (family, eval.py arguments): the sets of docs/research/neural.md, "Guide actions" and "Whole episodes".
SETS = [
    ("iid", ["--random", "48", "48", "0.2", "4", "--seed", "20000"]),
    ("iid", ["--random", "32", "32", "0.1", "4", "--seed", "20001"]),
    ("iid", ["--random", "64", "64", "0.15", "2", "--seed", "20002"]),
    ("rooms", ["--random", "32", "32", "0.05", "4", "--random-style", "rooms", "--seed", "30000"]),
    ("rooms", ["--random", "48", "48", "0.1", "4", "--random-style", "rooms", "--seed", "30001"]),
    ("rooms", ["--random", "64", "64", "0.0", "2", "--random-style", "rooms", "--seed", "30002"]),
]


def score(policy: str, args: list, out: Path) -> dict:
    """``eval.py --policy POLICY ARGS --episodes 2`` (its entry point, in this process; its table is not
    printed): the aggregate of its JSON."""
    with contextlib.redirect_stdout(io.StringIO()):
        eval_cli.main(["--policy", policy, *args, "--episodes", "2", "--json", str(out)])
    return json.loads(out.read_text())["aggregate"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="+")
    p.add_argument("--sets", nargs="+", default=["iid", "rooms"], choices=["iid", "rooms"])
    args = p.parse_args(argv)
    sets = [(f, a) for f, a in SETS if f in args.sets]
    names = [f"{f} {a[1]}x{a[2]}" for f, a in sets]
    print("| policy | " + " | ".join(names) + " | " + " | ".join(f"{f} mean" for f in args.sets) + " | all |")
    print("| --- |" + " ---: |" * (len(sets) + len(args.sets) + 1))
    with tempfile.TemporaryDirectory() as tmp:
        for policy in args.policies:
            cells, by = [], {f: [] for f in args.sets}
            for i, (family, a) in enumerate(sets):
                agg = score(policy, a, Path(tmp) / f"{i}.json")
                by[family].append(agg["steps_ratio"])
                cells.append(f"{agg['steps_ratio']:.3f}" if agg["coverage"] >= 1.0 else
                             f"{agg['steps_ratio']:.3f} (cov={agg['coverage']:.3f})")
            means = [sum(v) / len(v) for v in by.values()]
            every = [x for v in by.values() for x in v]
            print(f"| {policy} | " + " | ".join(cells) + " | " + " | ".join(f"{m:.3f}" for m in means)
                  + f" | {sum(every) / len(every):.3f} |", flush=True)


if __name__ == "__main__":
    with cli_errors():
        main()
