"""The learned team's weights against its start on fresh generated maps (docs/research/teams.md).

    python scripts/team_validate.py [--model team-es [more models]] [--teams 96] [--seed 31337] [--robots 16]

Scores the team weights of team models (default the shipped ``team-es``; each with its own units
and its weights per team size)
and the weights ES starts from (``permqn.learners.team_window.START_PARAMS``, in cells, with the
first model's local scorer) on generated maps of a seed that neither training nor the held-out
score uses: mixed maps (24-64 cells a side, independent cells and floor plans, density 0-0.3) at
K = 2, 4, 8, independent-cell maps at K = 4 and 16, and large mixed maps (96-160 cells a side) at
K = 4 and 16 (larger than any training map). Prints the mean makespan ratio of each (lower is better).
These generated sets are where team models are compared and selected; the shipped maps and
Berlin_1_256, which docs/teams.md reports, are not used.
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
    p.add_argument("--model", nargs="+", default=["team-es"], help="team models' names or checkpoints")
    p.add_argument("--teams", type=int, default=96, help="generated maps per team size")
    p.add_argument("--seed", type=int, default=31337)
    p.add_argument("--robots", type=int, nargs="+", help="only the sets of these team sizes (default: every set)")
    p.add_argument("--no-start", action="store_true", help="leave out the start weights' row")
    args = p.parse_args(argv)
    if args.teams < 1:
        raise InputError("--teams", f"must be >= 1, got {args.teams}")
    import numpy as np
    import torch

    from permqn.common import checkpoint, names
    from permqn.common.maps import RandomMaps
    from permqn.learners import team_train, team_window

    torch.set_num_threads(1)
    candidates = {}
    for model in args.model:
        path = names.model_path(model, "--model")
        ck = checkpoint.read_checkpoint(path)
        if ck["kind"] != "team-window":
            raise InputError(path, f"is a {ck['kind']} checkpoint, not a team model")
        if not candidates and not args.no_start:
            weights, radius = torch.as_tensor(ck["weights"], dtype=torch.float64), int(ck["radius"])
            candidates["start (START_PARAMS)"] = lambda env, w=weights, r=radius: team_window.TeamWindowPolicy(
                w, r, np.array(team_window.START_PARAMS), shared=True)
        candidates[model] = team_window.policy_from_checkpoint(ck, path)
    small, large = ((24, 64), (24, 64)), ((96, 160), (96, 160))
    sets = ([("mixed", small, K, args.teams) for K in (2, 4, 8)]
            + [("iid", small, 4, args.teams // 2), ("iid", small, 16, args.teams // 2),
               ("mixed", large, 4, args.teams // 4), ("mixed", large, 16, args.teams // 4)])
    if args.robots:
        sizes = sorted({s[2] for s in sets})
        sets = [s for s in sets if s[2] in args.robots]
        if not sets:
            raise InputError("--robots", f"no set has a team of {args.robots} robots (the sets have {sizes})")
    label = lambda style, size, K: f"{style}{'-L' if size is large else ''} K={K}"  # noqa: E731
    print(f"{'weights':<24}" + "".join(f"{label(*s[:3]):>14}" for s in sets) + f"{'mean':>10}")
    for name, make_policy in candidates.items():
        row = []
        for style, (hs, ws), K, teams in sets:
            env = team_train.make_team_envs(RandomMaps(hs, ws, (0.0, 0.3), style=style), [K], max(1, teams), 0)[K]
            row.append(float(team_window.makespan_ratios(env, make_policy(env), args.seed).mean()))
        print(f"{name:<24}" + "".join(f"{v:>14.4f}" for v in row) + f"{np.mean(row):>10.4f}", flush=True)


if __name__ == "__main__":
    with cli_errors():
        main()
