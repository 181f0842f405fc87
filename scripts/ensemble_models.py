"""Combine DQN checkpoints trained alike (different seeds) into one ensemble checkpoint.

    python scripts/ensemble_models.py A.pt B.pt C.pt --out permqn/data/models/ensemble.pt

The ensemble's greedy action is the argmax of the mean of the members' outputs
(:class:`permqn.learners.ensemble.QEnsemble`); it loads in eval.py like any checkpoint. The members
must share their observation, channels and config (the seed aside): a mismatch is a one-line error
naming the file (exit 2), and nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common import checkpoint  # noqa: E402
from permqn.learners.ensemble import ensemble_checkpoint  # noqa: E402
from permqn.common.errors import InputError, cli_errors  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path, help="two or more kind: dqn checkpoints")
    p.add_argument("--out", type=Path, required=True, help="the ensemble checkpoint to write")
    args = p.parse_args(argv)
    with cli_errors():
        ckpt = ensemble_checkpoint(args.checkpoints)
        try:
            checkpoint.save(ckpt, args.out)
        except OSError as err:
            raise InputError(args.out, f"cannot write the ensemble: {err.strerror or err}") from None
    seeds = ", ".join(str(m["seed"]) for m in ckpt["members"])
    print(f"wrote {args.out}: an ensemble of {ckpt['ensemble']} networks (seeds {seeds}); evaluate it with: "
          f"python eval.py --policy {args.out} --maps permqn/data/maps --episodes 3 --seed 0")


if __name__ == "__main__":
    main()
