"""Evaluate a policy (a classical baseline or a trained checkpoint) on maps (SPEC section 7).

    python eval.py --policy frontier --maps permqn/data/maps/random-32-32-20.map --episodes 3 \
        --seed 0 --json out.json --plot plots/
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from permqn.errors import InputError, cli_errors

BASELINES = ("random", "frontier", "boustrophedon")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="random | frontier | boustrophedon | PATH/TO/checkpoint.pt")
    p.add_argument("--maps", nargs="*", default=[], help="map files or directories")
    p.add_argument("--random", nargs=4, metavar=("H", "W", "DENSITY", "COUNT"), help="also generated maps")
    p.add_argument("--start", nargs=2, type=int, metavar=("ROW", "COL"), help="base cell (default: seeded random)")
    p.add_argument("--budget-factor", type=float, default=3.0, help="energy budget = F x n_free (default 3)")
    p.add_argument("--return-to-base", action="store_true", help="success needs the robot back at the base")
    p.add_argument("--safe-return", action="store_true", help="wrap the policy in the safe-return rule")
    p.add_argument("--recharge", type=int, default=0, metavar="CHARGES",
                   help="recharge mission: at most CHARGES charges at the base (implies --return-to-base)")
    p.add_argument("--charge-steps", type=int, default=1, help="steps one charge lasts (default 1)")
    p.add_argument("--dynamic-obstacles", type=int, default=0, metavar="K", help="K randomly walking obstacles")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--plot", type=Path, help="write a PNG per map here")
    p.add_argument("--device", default="cpu")
    return p.parse_args(argv)


def print_table(result: dict) -> None:
    cols = ("coverage", "steps", "steps_ratio", "t99", "bumps", "revisits", "returned", "success")
    cols += tuple(c for c in ("stranded", "charges", "shield_steps") if c in result["aggregate"])
    print(f"{'map':<28}" + "".join(f"{c:>12}" for c in cols))
    for row in result["per_map"] + [dict(result["aggregate"], map="(mean over maps)")]:
        cells = [row.get(c) for c in cols]
        print(f"{row['map'][:27]:<28}" + "".join(f"{'-':>12}" if v is None else f"{v:>12.3f}" for v in cells))


def write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


def main(argv=None) -> None:
    args = parse_args(argv)
    import torch

    from permqn import baselines
    from permqn.agents import checkpoint_policy
    from permqn.evaluation import evaluate_maps
    from permqn.maps import list_maps

    if args.episodes < 1:
        raise InputError("--episodes", f"must be at least 1, got {args.episodes}")
    if args.budget_factor <= 0:
        raise InputError("--budget-factor", f"must be positive, got {args.budget_factor}")
    if args.recharge < 0:
        raise InputError("--recharge", f"must be >= 0, got {args.recharge}")
    if args.charge_steps < 1:
        raise InputError("--charge-steps", f"must be >= 1, got {args.charge_steps}")
    if args.dynamic_obstacles < 0:
        raise InputError("--dynamic-obstacles", f"must be >= 0, got {args.dynamic_obstacles}")
    map_paths = list_maps(args.maps)
    random_maps = None
    if args.random:
        try:
            h, w, density, count = int(args.random[0]), int(args.random[1]), float(args.random[2]), int(args.random[3])
        except ValueError:
            raise InputError("--random", f"expected H W DENSITY COUNT, got {' '.join(args.random)}") from None
        random_maps = (h, w, density, count)
    if not map_paths and random_maps is None:
        raise InputError("--maps", "no maps given (use --maps FILE_OR_DIR or --random H W DENSITY COUNT)")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", "CUDA was asked for but is not available")

    if args.device == "cpu":
        # Evaluation steps small batches: torch's per-op threading costs more than it gains there.
        torch.set_num_threads(1)
    env_kwargs: dict = {}
    if args.policy in BASELINES:
        # The classical baselines read the known map, not the network observation: keep it tiny.
        env_kwargs = dict(obs_crop=3, obs_scales=(1,), obs_global=False)
        make = lambda env: baselines.make_baseline(args.policy, env, seed=args.seed)  # noqa: E731
    else:
        env_kwargs, make = checkpoint_policy(args.policy)
    # Missions (docs/missions.md): every mission has the dock action.
    mission = args.return_to_base or args.recharge > 0
    env_kwargs = dict(env_kwargs, dock=mission, recharge=args.recharge, charge_steps=args.charge_steps,
                      dynamic_obstacles=args.dynamic_obstacles)
    make_policy = (lambda env: baselines.SafeReturn(make(env), env)) if args.safe_return else make

    result, figures = evaluate_maps(
        make_policy, map_paths, episodes=args.episodes, seed=args.seed,
        start=args.start, budget_factor=args.budget_factor, return_to_base=args.return_to_base,
        random_maps=random_maps, plot_dir=args.plot, device=args.device, env_kwargs=env_kwargs,
        progress=lambda name: print(f"evaluated {name}", file=sys.stderr),
    )
    result = {"policy": args.policy, "seed": args.seed, "episodes": args.episodes,
              "budget_factor": args.budget_factor, "return_to_base": args.return_to_base or args.recharge > 0,
              "recharge": args.recharge, "charge_steps": args.charge_steps, "safe_return": args.safe_return,
              "dynamic_obstacles": args.dynamic_obstacles, **result}
    print_table(result)
    # Outputs are written only once everything has been computed: no half-written results.
    if args.json:
        write_json_atomic(args.json, result)
    if args.plot:
        args.plot.mkdir(parents=True, exist_ok=True)
        for name, fig in figures.items():
            fig.savefig(args.plot / f"{name}.png")


if __name__ == "__main__":
    with cli_errors():
        main()
