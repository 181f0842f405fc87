"""Train the region Q-network (permqn.learners.region_qnet) on generated maps and compare it with the
classical planners on held-out generated maps.

    python scripts/train_regions.py --macro-steps 300 --seed 0
    python scripts/train_regions.py --compare-only runs/regions/checkpoint.pt
    python scripts/train_regions.py --compare-only          # the rules only: nearest-region, frontier, warnsdorff

Writes RUN_DIR/checkpoint.pt (kind "region-dqn"), TensorBoard scalars under RUN_DIR/tensorboard
(train/, eval/) and RUN_DIR/compare.json: mean steps_ratio and coverage of the region agent, the
nearest-region rule, frontier and warnsdorff on the same maps and bases (maps drawn from seed + 2000,
never trained on).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from permqn.common.checkpoint import write_json  # noqa: E402
from permqn.common.maps import RandomMaps  # noqa: E402
from permqn.learners.region_qnet import RegionTrainConfig, compare_on_maps, load_region_net, train_regions  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--macro-steps", type=int, default=300, help="env steps of the batch (decisions per robot)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--map-size", type=int, default=24)
    p.add_argument("--region", type=int, default=8, help="region side G in cells")
    p.add_argument("--batch", type=int, default=4, help="robots acting side by side")
    p.add_argument("--width", type=int, default=16, help="channels of the U-Net at full resolution")
    p.add_argument("--replay", choices=("perm", "uniform"), default="perm")
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--demo-macro-steps", type=int, default=0,
                   help="DQfD warm start: env steps of the nearest-region rule stored as demonstrations (0 = off)")
    p.add_argument("--pretrain-updates", type=int, default=0, help="updates on the demonstrations alone")
    p.add_argument("--margin-weight", type=float, default=1.0, help="weight of the large-margin loss")
    p.add_argument("--run-dir", default="runs/regions")
    p.add_argument("--compare-maps", type=int, default=3, help="held-out generated maps of the comparison (0 = none)")
    p.add_argument("--episodes", type=int, default=3, help="episodes (bases) per comparison map")
    p.add_argument("--compare-only", metavar="CHECKPOINT", nargs="?", const="",
                   help="skip training; compare this checkpoint (none given: the rules only)")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 keeps runs reproducible and small)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    run_dir = Path(args.run_dir)
    cfg = RegionTrainConfig(map_size=args.map_size, region=args.region, batch=args.batch, width=args.width,
                            macro_steps=args.macro_steps, replay=args.replay, eval_every=args.eval_every,
                            seed=args.seed, demo_macro_steps=args.demo_macro_steps,
                            pretrain_updates=args.pretrain_updates, margin_weight=args.margin_weight)
    t0 = time.time()
    if args.compare_only is not None:
        net = load_region_net(args.compare_only) if args.compare_only else None
    else:
        out = train_regions(cfg, run_dir=run_dir, tensorboard=not args.no_tensorboard, progress=print)
        net = out["net"].eval()
        print(f"trained {cfg.macro_steps} macro steps in {time.time() - t0:.0f} s -> {run_dir / 'checkpoint.pt'}")
    if args.compare_maps:
        maps = RandomMaps(cfg.map_size, cfg.map_size, tuple(cfg.density))
        grids = [g.numpy() for g in maps.sample(args.compare_maps, torch.Generator().manual_seed(args.seed + 2000))]
        result = compare_on_maps(net, grids, episodes=args.episodes, seed=args.seed, region=args.region)
        for name, row in result.items():
            per_map = " ".join(f"{v:.3f}" for v in row["per_map"])
            print(f"{name:15s} steps_ratio {row['steps_ratio']:.3f} coverage {row['coverage']:.3f}  per map {per_map}")
        write_json(run_dir / "compare.json", {"maps": args.compare_maps, "episodes": args.episodes,
                                               "seed": args.seed, "map_size": cfg.map_size,
                                               "density": list(cfg.density), "results": result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
