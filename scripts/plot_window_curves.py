"""Plot the ES learning curves of window checkpoints (held-out steps_ratio against generations).

    python scripts/plot_window_curves.py CKPT [CKPT ...] --out docs/research/window-es-curves.png

Each ``kind: window`` checkpoint holds its run's held-out curve (``history``: the weights scored
every 10 generations on fixed generated maps, as a ratio to Warnsdorff's rule, the start, on the
same maps). The curves are also written next to the figure as JSON (same name, ``.json``), so the
figure can be redrawn without the checkpoints.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common.errors import InputError, cli_errors  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "research" / "window-es-curves.png")
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from permqn.common import checkpoint
    from permqn.common.checkpoint import read_checkpoint

    curves, recipes = {}, set()
    for path in args.checkpoints:
        ckpt = read_checkpoint(path)
        if ckpt["kind"] != "window" or not ckpt.get("history"):
            raise InputError(path, "not a window checkpoint with a training history")
        train = ckpt.get("train") or {}
        try:
            pts = [(int(r["generation"]), float(r["ratio_to_start"])) for r in ckpt["history"]]
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"its history has no held-out ratio per generation ({e}): written by an older "
                                   "train_window.py?") from None
        curves[f"seed {train.get('seed', '?')} ({path.name})"] = pts
        recipes.add((train.get("robots", "?"), train.get("population", "?"), train.get("holdout", "?")))
    # the labels name the runs' recipe when they share one, read off their checkpoints
    robots, pairs, holdout = recipes.pop() if len(recipes) == 1 else ("various",) * 3
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for label, pts in curves.items():
        ax.plot([g for g, _ in pts], [v for _, v in pts], marker=".", label=label)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="Warnsdorff's rule (the start)")
    ax.set_xlabel(f"ES generation ({robots} generated maps, {pairs} antithetic pairs each)")
    ax.set_ylabel("held-out steps_ratio / Warnsdorff's")
    ax.set_title(f"window scorer: held-out curve ({holdout} generated maps per run)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write(args.out, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)
    checkpoint.write_json(args.out.with_suffix(".json"), curves)
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    with cli_errors():
        main()
