"""Evaluate a policy (a classical baseline or a trained checkpoint) on maps (docs/spec.md#command-line).

    python eval.py --policy frontier --maps permqn/data/maps/random-32-32-20.map --episodes 3 \
        --seed 0 --json out.json --plot plots/ --animate plots/

A team of K robots covering each map together (docs/teams.md)::

    python eval.py --policy coordinated-frontier --robots 4 --maps permqn/data/maps/random-32-32-20.map \
        --json team.json --gif team.gif

Every argument is checked before anything runs; outputs (JSON, PNGs, GIFs) are written only once
every map has been evaluated, so a failed run leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from permqn.common import names
from permqn.common.errors import InputError, cli_errors

BASELINES = names.PLANNERS
#: The most robots of a team (permqn.world.team.MAX_ROBOTS, here without importing torch).
MAX_ROBOTS = 64


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True,
                   help="a planner (random | frontier | warnsdorff | boustrophedon; known-map, the near-optimal tour, "
                        "and known-map-greedy are privileged references that see the true map) | "
                        "a team planner or team model with --robots "
                        f"({' | '.join(names.TEAM_PLANNERS + names.TEAM_MODELS)}) | "
                        f"a shipped model ({', '.join(names.model_names())}) | PATH/TO/checkpoint.pt")
    p.add_argument("--maps", nargs="*", default=[], help="map files or directories")
    p.add_argument("--random", nargs=4, metavar=("H", "W", "DENSITY", "COUNT"), help="also generated maps")
    p.add_argument("--random-style", choices=["iid", "rooms", "mixed"], default="iid",
                   help="--random maps: independent cells (iid), floor plans with DENSITY as clutter (rooms), or half "
                        "and half (default iid)")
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
    p.add_argument("--plot", type=Path, help="write a PNG per map here (cropped to the coverable area)")
    p.add_argument("--animate", type=Path, metavar="DIR", help="write a GIF of each map's first episode here")
    p.add_argument("--cell-size", type=float, help="coarsen map files: metres for a ROS .yaml map, "
                                                   "else a whole number of pixels per cell")
    p.add_argument("--memory-limit-gb", type=float, help="refuse maps whose estimated memory exceeds this "
                                                         "(default: half of this machine's memory)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--robots", type=int, metavar="K",
                   help=f"robots per team (1-{MAX_ROBOTS}) for the team policies "
                        f"({', '.join(names.TEAM_PLANNERS + names.TEAM_MODELS)}, a team checkpoint); "
                        "with 1 and a single-robot policy the run is the plain one")
    p.add_argument("--comm-range", type=int, metavar="CELLS",
                   help="team policies: robots share their maps only within this Chebyshev distance "
                        "(default: full communication)")
    p.add_argument("--gif", type=Path, metavar="PATH",
                   help="team policies: write the first map's first episode as a GIF, one colour per robot")
    p.add_argument("--workers", type=int, default=1,
                   help="maps evaluated in parallel: processes, or Ray tasks when RAY_ADDRESS is set (same JSON)")
    return p.parse_args(argv)


def print_table(result: dict) -> None:
    cols = ("coverage", "steps", "steps_ratio", "t99", "bumps", "revisits", "returned", "success")
    cols += tuple(c for c in ("stranded", "charges", "shield_steps") if c in result["aggregate"])
    w = max(12, *(len(c) + 1 for c in cols))  # every header keeps a space before it
    print(f"{'map':<28}" + "".join(f"{c:>{w}}" for c in cols))
    for row in result["per_map"] + [dict(result["aggregate"], map="(mean over maps)")]:
        cells = [row.get(c) for c in cols]
        print(f"{row['map'][:27]:<28}" + "".join(f"{'-':>{w}}" if v is None else f"{v:>{w}.3f}" for v in cells))


def parse_random(values: list) -> tuple:
    """``--random H W DENSITY COUNT`` checked: H, W >= 2, DENSITY in [0, 1), COUNT >= 1."""
    try:
        h, w, density, count = int(values[0]), int(values[1]), float(values[2]), int(values[3])
    except ValueError:
        raise InputError("--random", f"expected H W DENSITY COUNT, got {' '.join(values)}") from None
    if h < 2 or w < 2:
        raise InputError("--random", f"H and W must be at least 2, got {h} {w}")
    if not 0.0 <= density < 1.0:
        raise InputError("--random", f"DENSITY must lie in [0, 1), got {density}")
    if count < 1:
        raise InputError("--random", f"COUNT must be at least 1, got {count}")
    return h, w, density, count


def check_args(args: argparse.Namespace) -> None:
    """The checks of the plain number options."""
    if args.episodes < 1:
        raise InputError("--episodes", f"must be at least 1, got {args.episodes}")
    if args.workers < 1:
        raise InputError("--workers", f"must be at least 1, got {args.workers}")
    if not args.budget_factor > 0:
        raise InputError("--budget-factor", f"must be positive, got {args.budget_factor}")
    if args.recharge < 0:
        raise InputError("--recharge", f"must be >= 0, got {args.recharge}")
    if args.charge_steps < 1:
        raise InputError("--charge-steps", f"must be >= 1, got {args.charge_steps}")
    if args.dynamic_obstacles < 0:
        raise InputError("--dynamic-obstacles", f"must be >= 0, got {args.dynamic_obstacles}")
    if args.seed < 0:
        raise InputError("--seed", f"must be >= 0, got {args.seed}")
    if args.start is not None and min(args.start) < 0:
        raise InputError("--start", f"must be two integers >= 0, got {args.start}")
    if args.cell_size is not None and not args.cell_size > 0:
        raise InputError("--cell-size", f"must be positive, got {args.cell_size}")
    if args.memory_limit_gb is not None and not args.memory_limit_gb > 0:
        raise InputError("--memory-limit-gb", f"must be positive, got {args.memory_limit_gb}")
    if args.robots is not None and not 1 <= args.robots <= MAX_ROBOTS:
        raise InputError("--robots", f"must be from 1 to {MAX_ROBOTS}, got {args.robots}")
    if args.comm_range is not None and args.comm_range < 0:
        raise InputError("--comm-range", f"must be >= 0, got {args.comm_range}")
    team = args.policy in names.TEAM_PLANNERS or names.is_team_model(args.policy)
    args.team = team
    if args.robots is not None and args.robots > 1 and not team:
        raise InputError("--policy", f"{args.policy} drives one robot; with --robots {args.robots} use one of "
                                     f"{', '.join(names.TEAM_PLANNERS)} or a team model")
    for opt, value in (("--comm-range", args.comm_range), ("--gif", args.gif)):
        if value is not None and not team:
            raise InputError(opt, f"needs a team policy ({', '.join(names.TEAM_PLANNERS)}) or a team model")
    if team and args.plot is not None:
        raise InputError("--plot", "is not drawn for teams (use --gif or --animate)")
    if team and args.workers > 1:
        raise InputError("--workers", "team evaluation runs in one process (use --workers 1)")
    if args.gif is not None and args.gif.exists() and args.gif.is_dir():
        raise InputError("--gif", f"{args.gif} exists and is a directory")
    for opt in ("json", "plot", "animate"):
        path = getattr(args, opt)
        if path is not None and path.exists() and (path.is_dir() if opt == "json" else not path.is_dir()):
            raise InputError(f"--{opt}", f"{path} exists and is {'a directory' if opt == 'json' else 'not a directory'}")


def main(argv=None) -> None:
    args = parse_args(argv)
    check_args(args)  # before the heavy imports: a typo is reported at once
    if args.random_style != "iid" and not args.random:
        raise InputError("--random-style", "needs --random H W DENSITY COUNT (it styles the generated maps)")
    random_maps = (*parse_random(args.random), args.random_style) if args.random else None
    import torch

    from permqn.planners import make_baseline
    from permqn.common import checkpoint
    from permqn.planners.safety import SafeReturn
    from permqn.learners import checkpoint_policy
    from permqn.evaluation.episodes import evaluate_maps
    from permqn.common.maps import check_memory, list_maps

    if random_maps is not None:  # before the maps are drawn (evaluate_maps checks too, naming its argument)
        check_memory(*random_maps[:2], args.episodes, args.memory_limit_gb, "--random", generated=random_maps[3])
    map_paths = list_maps(args.maps)
    if not map_paths and random_maps is None:
        raise InputError("--maps", "no maps given (use --maps FILE_OR_DIR or --random H W DENSITY COUNT)")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", "CUDA was asked for but is not available")

    if args.device == "cpu":
        # Evaluation steps small batches: torch's per-op threading costs more than it gains there.
        torch.set_num_threads(1)
    if args.team:
        return main_team(args, map_paths, random_maps)
    env_kwargs: dict = {}
    if args.policy in BASELINES:
        # The classical baselines read the known map, not the network observation: keep it tiny.
        env_kwargs = dict(obs_crop=3, obs_scales=(1,), obs_global=False)
        make = lambda env: make_baseline(args.policy, env, seed=args.seed)  # noqa: E731
    else:
        env_kwargs, make = checkpoint_policy(names.model_path(args.policy))
    # Missions (docs/missions.md): every mission has the dock action.
    mission = args.return_to_base or args.recharge > 0
    # A mission-trained checkpoint keeps its action set (dock) and mission channels in any evaluation.
    env_kwargs = dict(env_kwargs, dock=mission or bool(env_kwargs.get("dock", False)), recharge=args.recharge,
                      charge_steps=args.charge_steps, dynamic_obstacles=args.dynamic_obstacles)
    make_policy = (lambda env: SafeReturn(make(env), env)) if args.safe_return else make

    result, figures = evaluate_maps(
        make_policy, map_paths, episodes=args.episodes, seed=args.seed,
        start=args.start, budget_factor=args.budget_factor, return_to_base=args.return_to_base,
        random_maps=random_maps, plot_dir=args.plot, device=args.device, env_kwargs=env_kwargs,
        progress=lambda name: print(f"evaluated {name}", file=sys.stderr),
        animate=args.animate is not None, cell_size=args.cell_size, memory_limit_gb=args.memory_limit_gb,
        workers=args.workers,
    )
    result = {"policy": args.policy, "seed": args.seed, "episodes": args.episodes,
              "budget_factor": args.budget_factor, "return_to_base": args.return_to_base or args.recharge > 0,
              "recharge": args.recharge, "charge_steps": args.charge_steps, "safe_return": args.safe_return,
              "dynamic_obstacles": args.dynamic_obstacles, **result}
    print_table(result)
    # Outputs are written only once everything has been computed: no half-written results.
    if args.json:
        checkpoint.write_json(args.json, result)
    if args.plot:
        args.plot.mkdir(parents=True, exist_ok=True)
        for name, fig in figures.items():
            if not name.endswith(".gif"):
                fig.savefig(args.plot / f"{name}.png")
    if args.animate:
        from permqn.evaluation.plotting import save_gif

        for name, frames in figures.items():
            if name.endswith(".gif"):
                save_gif(frames, args.animate / name)
                print(f"wrote {args.animate / name}", file=sys.stderr)


def main_team(args: argparse.Namespace, map_paths: list, random_maps) -> None:
    """``eval.py --policy TEAM-PLANNER|TEAM-MODEL --robots K``: the team evaluation (docs/teams.md)."""
    from permqn.common import checkpoint
    from permqn.evaluation.team_episodes import evaluate_team_maps
    from permqn.planners.team import TeamSafeReturn, make_team_policy

    if args.policy in names.TEAM_PLANNERS:
        make = lambda env: make_team_policy(args.policy, env, seed=args.seed, safe_return=args.safe_return)  # noqa: E731
    else:
        from permqn.learners import team_checkpoint_policy

        model = team_checkpoint_policy(names.model_path(args.policy))
        make = (lambda env: TeamSafeReturn(model(env), env)) if args.safe_return else model
    robots = 1 if args.robots is None else args.robots
    mission = args.return_to_base or args.recharge > 0
    env_kwargs = dict(dock=mission, recharge=args.recharge, charge_steps=args.charge_steps,
                      dynamic_obstacles=args.dynamic_obstacles, comm_range=args.comm_range)
    animate = args.animate is not None or args.gif is not None
    try:
        result, figures = evaluate_team_maps(
            make, map_paths, robots=robots, episodes=args.episodes, seed=args.seed, start=args.start,
            budget_factor=args.budget_factor, return_to_base=args.return_to_base, random_maps=random_maps,
            device=args.device, env_kwargs=env_kwargs, animate=animate, cell_size=args.cell_size,
            memory_limit_gb=args.memory_limit_gb, progress=lambda name: print(f"evaluated {name}", file=sys.stderr))
    except InputError as err:  # the team's options under their command-line names
        if err.source in ("robots", "dynamic_obstacles", "comm_range"):
            raise InputError("--" + err.source.replace("_", "-"), err.problem) from None
        raise
    result = {"policy": args.policy, "robots": robots, "comm_range": args.comm_range, "seed": args.seed,
              "episodes": args.episodes, "budget_factor": args.budget_factor, "return_to_base": mission,
              "recharge": args.recharge, "charge_steps": args.charge_steps, "safe_return": args.safe_return,
              "dynamic_obstacles": args.dynamic_obstacles, **result}
    print_team_table(result)
    if args.json:
        checkpoint.write_json(args.json, result)
    gifs = [(name, frames) for name, frames in figures.items()]
    if gifs:
        from permqn.evaluation.plotting import save_gif

        if args.gif is not None:
            save_gif(gifs[0][1], args.gif)
            print(f"wrote {args.gif}", file=sys.stderr)
        if args.animate is not None:
            for name, frames in gifs:
                save_gif(frames, args.animate / name)
                print(f"wrote {args.animate / name}", file=sys.stderr)


def print_team_table(result: dict) -> None:
    cols = ("coverage", "makespan", "makespan_ratio", "total_steps", "overlap", "idle_share", "robot_blocks",
            "success")
    w = max(12, *(len(c) + 1 for c in cols))
    print(f"{'map':<28}" + "".join(f"{c:>{w}}" for c in cols))
    for row in result["per_map"] + [dict(result["aggregate"], map="(mean over maps)")]:
        cells = [row.get(c) for c in cols]
        print(f"{row['map'][:27]:<28}" + "".join(f"{'-':>{w}}" if v is None else f"{v:>{w}.3f}" for v in cells))


def run() -> None:
    """The ``permqn-eval`` console command: :func:`main` with one-line errors (exit code 2)."""
    with cli_errors():
        main()


if __name__ == "__main__":
    run()
