"""CUDA checks and throughput of the world in one call: run this whenever a GPU is at hand.

    python bench/gpu_check.py                  # on a CUDA machine: checks, then B up to 65,536
    python bench/gpu_check.py --quick --device cpu   # the CI smoke run (no GPU needed)

1. Correctness: the same maps, seed and random actions are stepped on the CPU and on ``--device``;
   every step's positions, observations, rewards and done flags must be equal (dynamic obstacles off:
   their random walk draws from a device generator, whose stream differs between devices). With the
   guide channel on as well.
2. Throughput: robot-steps/s of ``env.step`` and of ``env._step`` for each map size and batch size,
   with the reset time (synchronised timings).

Exit code 1 when a check fails.
"""

from __future__ import annotations

import argparse
import sys
import time

import common  # noqa: F401  (puts the repository root on sys.path)
from common import format_info, machine_info, table

import torch
from tensordict import TensorDict

from permqn.envs.coverage import CoverageEnv
from permqn.common.maps import RandomMaps

CHECK_KEYS = ("position", "observation", "reward", "done", "coverage", "state", "free_unvisited")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="device to check against the CPU (default cuda)")
    p.add_argument("--quick", action="store_true", help="small batches and few steps (CI smoke)")
    p.add_argument("--maps", type=int, nargs="+", default=None, help="map sides (default 32 128)")
    p.add_argument("--batch", type=int, nargs="+", default=None,
                   help="batch sizes of the throughput table (default 1024 4096 16384 65536)")
    p.add_argument("--steps", type=int, default=None, help="timed steps per configuration (default 50)")
    p.add_argument("--check-steps", type=int, default=None, help="steps of the CPU/device comparison (default 200)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    quick = args.quick
    args.maps = args.maps or ([16] if quick else [32, 128])
    args.batch = args.batch or ([8, 64] if quick else [1024, 4096, 16384, 65536])
    args.steps = args.steps or (5 if quick else 50)
    args.check_steps = args.check_steps or (20 if quick else 200)
    return args


def sync_of(device: str):
    return (lambda: torch.cuda.synchronize()) if str(device).startswith("cuda") else (lambda: None)


def check_trajectories(device: str, hw: int, B: int, steps: int, seed: int, **options) -> list[str]:
    """Step a CPU env and a ``device`` env side by side; return the mismatches (empty = equal)."""
    envs = [CoverageEnv(RandomMaps(hw, hw, 0.2), batch_size=(B,), seed=seed, device=d, max_steps=steps // 2,
                        **options) for d in ("cpu", device)]
    tds = [e.reset() for e in envs]
    g = torch.Generator().manual_seed(seed)
    problems = []
    for t in range(steps):
        a = torch.randint(0, 4, (B,), generator=g)
        outs = []
        for i, e in enumerate(envs):
            tds[i].set("action", a.to(e.device))
            out, tds[i] = e.step_and_maybe_reset(tds[i])
            outs.append(out["next"])
        for key in CHECK_KEYS:
            x, y = outs[0][key], outs[1][key].cpu()
            if not torch.equal(x, y):
                problems.append(f"{hw}x{hw} B={B} {options or ''} step {t}: '{key}' differs")
        if problems:
            break
    return problems


def throughput(device: str, hw: int, B: int, steps: int, seed: int) -> list:
    sync = sync_of(device)
    env = CoverageEnv(RandomMaps(hw, hw, 0.2), batch_size=(B,), seed=seed, device=device)
    sync()
    t0 = time.perf_counter()
    env.reset()
    sync()
    t_reset = time.perf_counter() - t0
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, 4, (steps + 2, B), generator=g).to(device)
    tds = [TensorDict({"action": actions[i]}, batch_size=[B], device=device) for i in range(steps + 2)]
    env.step(tds[-1])
    env.step(tds[-2])
    rates = []
    for fn in (env.step, env._step):
        sync()
        t0 = time.perf_counter()
        for i in range(steps):
            fn(tds[i])
        sync()
        rates.append(B * steps / (time.perf_counter() - t0))
    return [device, f"{hw}x{hw}", B, f"{rates[0]:,.0f}", f"{rates[1]:,.0f}", f"{t_reset:.2f}"]


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("CUDA is not available here: run with --device cpu for a smoke run, or on a GPU machine.")
        return 2
    print("# GPU check: CPU vs device trajectories, then throughput")
    print(format_info(machine_info()))
    print(f"settings      : device {args.device}, maps {args.maps}, batch {args.batch}, {args.steps} timed steps, "
          f"{args.check_steps} checked steps, seed {args.seed}\n")
    problems = []
    for hw in args.maps:
        for options in ({}, {"obs_guide": True}, {"sensor_range": 3, "high_cost_density": 0.1}):
            problems += check_trajectories(args.device, hw, 16, args.check_steps, args.seed, **options)
    print("correctness   : " + ("CPU and device trajectories equal" if not problems else "FAILED"))
    for p in problems:
        print("  " + p)
    rows = []
    for hw in args.maps:
        for B in args.batch:
            try:
                rows.append(throughput(args.device, hw, B, args.steps, args.seed))
            except RuntimeError as err:  # out of memory at the largest batches
                rows.append([args.device, f"{hw}x{hw}", B, "error", str(err).splitlines()[0][:60], ""])
            print(" | ".join(str(c) for c in rows[-1]), flush=True)
            if args.device.startswith("cuda"):
                torch.cuda.empty_cache()
    print()
    print(table(rows, ["device", "map", "B", "steps/s env.step", "steps/s _step", "reset s"]))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
