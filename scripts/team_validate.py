"""The learned team's weights against its start on fresh generated maps (docs/research/teams.md).

    python scripts/team_validate.py [--model team-es] [--teams 96] [--seed 31337]

Scores the team weights of a team model (default the shipped ``team-es``) and the weights ES starts
from (``permqn.learners.team_window.START_PARAMS``, with the same local scorer) on generated maps
of a seed that neither training nor the held-out score uses: mixed maps (24-64 cells a side,
independent cells and floor plans, density 0-0.3) at K = 2, 4, 8, and independent-cell maps at
K = 4 and 16 (a team size never trained on). Prints the mean makespan ratio of each (lower is better).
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
    p.add_argument("--model", default="team-es", help="a team model's name or checkpoint")
    p.add_argument("--teams", type=int, default=96, help="generated maps per team size")
    p.add_argument("--seed", type=int, default=31337)
    args = p.parse_args(argv)
    if args.teams < 1:
        raise InputError("--teams", f"must be >= 1, got {args.teams}")
    import numpy as np
    import torch

    from permqn.common import checkpoint, names
    from permqn.common.maps import RandomMaps
    from permqn.learners import team_train, team_window

    torch.set_num_threads(1)
    path = names.model_path(args.model, "--model")
    ck = checkpoint.read_checkpoint(path)
    if ck["kind"] != "team-window":
        raise InputError(path, f"is a {ck['kind']} checkpoint, not a team model")
    weights, radius = torch.as_tensor(ck["weights"], dtype=torch.float64), int(ck["radius"])
    candidates = {"start (START_PARAMS)": np.array(team_window.START_PARAMS), args.model: team_window.check_params(ck["params"])}
    sets = [("mixed", K, args.teams) for K in (2, 4, 8)] + [("iid", 4, args.teams // 2), ("iid", 16, args.teams // 2)]
    print(f"{'weights':<24}" + "".join(f"{f'{s} K={K}':>14}" for s, K, _ in sets))
    for name, params in candidates.items():
        row = []
        for style, K, teams in sets:
            env = team_train.make_team_envs(RandomMaps((24, 64), (24, 64), (0.0, 0.3), style=style), [K], max(1, teams),
                                            0)[K]
            policy = team_window.TeamWindowPolicy(weights, radius, params, shared=True)
            row.append(float(team_window.makespan_ratios(env, policy, args.seed).mean()))
        print(f"{name:<24}" + "".join(f"{v:>14.4f}" for v in row), flush=True)


if __name__ == "__main__":
    with cli_errors():
        main()
