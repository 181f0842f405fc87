"""Print the weights of a window checkpoint as tables (the source of docs/research/neural.md, "What it learned").

    python scripts/window_weights.py permqn/data/models/window-es.pt

One table per block (the adjacent candidates' block, and the far block if the checkpoint has one):
a row per window row in the frame of the move (forward +R, ahead of the candidate, down to -R,
behind it; the robot stands at forward -1, side 0), a column per side offset (mirrored: side s
stands for +s and -s), each entry ``unknown / visited / known free`` (the weights of the three
classes; a blocked cell, a known obstacle or off the map, is the reference 0), then the heading
weight. Warnsdorff's rule, the start of ES, is -2 for an open cell at (0, 1) and (+1, 0), +1 for
the heading and 0 elsewhere (``window.warnsdorff_weights``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common.errors import InputError, cli_errors  # noqa: E402


def block_table(weights, radius: int, offset: int) -> str:
    """A markdown table of one block of ``weights`` starting at ``offset``."""
    from permqn.learners import window

    head = "| forward \\ side | " + " | ".join(f"{s}" for s in range(radius + 1)) + " |"
    rule = "| ---: | " + " | ".join("---" for _ in range(radius + 1)) + " |"
    rows = [head, rule]
    for f in range(radius, -radius - 1, -1):
        cells = []
        for s in range(radius + 1):
            cells.append(" / ".join(f"{float(weights[offset + window.weight_index(radius, f, s, c)]):+.2f}"
                                    for c in (window.OPEN_UNKNOWN, window.SEEN_VISITED, window.OPEN_FREE)))
        note = " (candidate)" if f == 0 else " (robot)" if f == -1 else ""
        rows.append(f"| {f:+d}{note} | " + " | ".join(cells) + " |")
    rows.append(f"\nheading: {float(weights[offset + window.block_size(radius) - 1]):+.2f}")
    return "\n".join(rows)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    args = p.parse_args(argv)

    from permqn.common.checkpoint import read_checkpoint
    from permqn.learners import window

    ckpt = read_checkpoint(args.checkpoint)
    if ckpt["kind"] != window.KIND:
        raise InputError(args.checkpoint, f"not a window checkpoint (kind: {ckpt['kind']})")
    radius, weights = int(ckpt["radius"]), ckpt["weights"]
    names = ["adjacent candidates"] + (["far moves"] if int(weights.shape[0]) == 2 * window.block_size(radius) else [])
    for i, name in enumerate(names):
        print(f"### {args.checkpoint.name}: {name} (entries: unknown / visited / known free)\n")
        print(block_table(weights, radius, i * window.block_size(radius)) + "\n")


if __name__ == "__main__":
    with cli_errors():
        main()
