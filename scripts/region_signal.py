"""How much a region choice can gain over the nearest region, and how much of it a region Q-network
learns from rollouts (permqn.learners.region_rollout).

    python scripts/region_signal.py oracle --style iid --size 24 --maps 6
    python scripts/region_signal.py signal --style rooms --size 32 --train-maps 45 --test-maps 15

``oracle``: mean steps_ratio of warnsdorff and of the privileged rollout choice of region on the same
generated maps (drawn from seed 2000) and bases (3 episodes a map, budget 3 x n_free), per map.
``signal``: decisions of warnsdorff's own episodes (the nearest-region rule, a random valid region
with probability 0.15) on generated training maps (seed 100) and held-out maps (seed 5000), each
labelled with every valid region's rollout cost; a RegionQNet with a distance channel fitted to the
costs by least squares; its held-out loss against the zero predictor's and the steps its greedy
choice gains per decision over the nearest region, beside the oracle's gain.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from permqn.common.checkpoint import write_json  # noqa: E402
from permqn.common.errors import InputError, cli_errors  # noqa: E402
from permqn.common.maps import RandomMaps  # noqa: E402
from permqn.envs.coverage import CoverageEnv  # noqa: E402
from permqn.evaluation.episodes import run_episodes  # noqa: E402
from permqn.learners.region_qnet import RegionQNet  # noqa: E402
from permqn.learners.region_rollout import (RolloutRegionStepPolicy, cost_dataset, decision_gain,  # noqa: E402
                                            fit_region_costs)
from permqn.planners import make_baseline  # noqa: E402

#: The density range of each map style (the selection sets' own kinds).
DENSITY = {"iid": (0.1, 0.25), "rooms": (0.0, 0.1)}


def _grids(style: str, size: int, n: int, seed: int) -> list[np.ndarray]:
    maps = RandomMaps(size, size, DENSITY[style], style=style)
    return [g.numpy() for g in maps.sample(n, torch.Generator().manual_seed(seed))]


def _env(grid: np.ndarray, seed: int, episodes: int) -> CoverageEnv:
    return CoverageEnv(torch.as_tensor(grid), batch_size=(episodes,), seed=seed, budget_factor=3.0,
                       include_known_map=True)


def oracle(args) -> dict:
    grids = _grids(args.style, args.size, args.maps, 2000)
    out = {}
    for name in ("warnsdorff", "rollout"):
        t0, per_map = time.time(), []
        for i, grid in enumerate(grids):
            env = _env(grid, i, 3)
            policy = make_baseline("warnsdorff", env) if name == "warnsdorff" else RolloutRegionStepPolicy(
                env, region=args.region)
            finals, _ = run_episodes(env, policy)
            per_map.append(float(np.mean([f["steps_ratio"] for f in finals])))
        out[name] = {"steps_ratio": float(np.mean(per_map)), "per_map": per_map, "seconds": time.time() - t0}
        print(f"| {name} | {np.mean(per_map):.4f} | {' '.join(f'{r:.3f}' for r in per_map)} |", flush=True)
    ratio = np.mean(np.array(out["rollout"]["per_map"]) / np.array(out["warnsdorff"]["per_map"]))
    print(f"rollout / warnsdorff, mean per map: {ratio:.3f}")
    return out


def _records(style: str, size: int, n: int, seed: int, region: int) -> list[dict]:
    records = []
    for i, grid in enumerate(_grids(style, size, n, seed)):
        env = _env(grid, seed + i, 4)
        policy = RolloutRegionStepPolicy(env, region=region, record=True, epsilon=0.15, seed=seed + i,
                                         follow_nearest=True)
        run_episodes(env, policy)
        records += policy.records
    return records


def signal(args) -> dict:
    t0 = time.time()
    train = cost_dataset(_records(args.style, args.size, args.train_maps, 100, args.region))
    test = cost_dataset(_records(args.style, args.size, args.test_maps, 5000, args.region))
    print(f"decisions: {len(train['y'])} training, {len(test['y'])} held-out ({time.time() - t0:.0f} s)", flush=True)
    torch.manual_seed(args.seed)
    net = RegionQNet(in_channels=train["x"].shape[1], width=args.width, region=args.region)
    rows = []

    def report(epoch, model):
        row = {"epoch": epoch, **decision_gain(model.eval(), test), "seconds": time.time() - t0}
        model.train()
        rows.append(row)
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)

    fit_region_costs(net, train, epochs=args.epochs, seed=args.seed, progress=report)
    return {"train_decisions": len(train["y"]), "test_decisions": len(test["y"]), "epochs": rows}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("oracle", "signal"))
    p.add_argument("--style", choices=tuple(DENSITY), default="iid")
    p.add_argument("--size", type=int, default=24)
    p.add_argument("--region", type=int, default=8)
    p.add_argument("--maps", type=int, default=6, help="oracle: maps")
    p.add_argument("--train-maps", type=int, default=150)
    p.add_argument("--test-maps", type=int, default=40)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    for key in ("size", "region", "maps", "train_maps", "test_maps", "epochs", "width"):
        if getattr(args, key) < 1:
            raise InputError(f"--{key.replace('_', '-')}", f"must be >= 1, got {getattr(args, key)}")
    torch.set_num_threads(1)
    out = oracle(args) if args.what == "oracle" else signal(args)
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    with cli_errors():
        main()
