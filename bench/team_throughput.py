"""Robot-steps per second of teams (``TeamWorld``, B teams x K robots) against today's one-robot world.

    python bench/team_throughput.py                     # B x K = 1024 robots on 128 x 128 maps
    python bench/team_throughput.py --robots 1 4 16 64 --total 1024 --size 128 --steps 50 --threads 1
    python bench/team_throughput.py --quick             # smoke: 16 robots on 16 x 16 maps, a few steps

Every row steps ``--total`` robots with pre-drawn random moves on random maps (``RandomMaps``,
density 0.2, one map per team): first ``World`` itself at batch ``--total`` (the single-robot
world, no team), then ``TeamWorld`` with K robots per team and ``--total / K`` teams (full
communication; with ``--comm-range`` also limited communication). Both on the fused CPU kernels
where they apply (the world step and the occupancy rule) and on the torch ops (``fused off``),
side by side. Resets are not timed. A team step includes its outcome (the episode
ends); the row ``World step + outcome`` is the single-robot world doing the same.
A robot-step is one robot taking one action: ``B * K * steps / s``; each row is timed
``--repeat`` times (interleaved with the other rows, each time on a fresh world) and the median
is printed, with its rate as a multiple of ``World step + outcome``'s (``x world``). With ``--env`` the
``TeamEnv`` (torchrl glue, observation crops and action masks) is timed too.
"""

from __future__ import annotations

import argparse
import time

import common  # noqa: F401  (puts the repository root on sys.path)
from common import format_info, machine_info

import numpy as np
import torch

from permqn.common.maps import RandomMaps
from permqn.world.core import World
from permqn.world.team import TeamWorld


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[1, 4, 16, 64], help="K values")
    p.add_argument("--total", type=int, default=1024, help="robots in all, B x K")
    p.add_argument("--size", type=int, default=128, help="map side")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=5, help="timings per row (the median is printed)")
    p.add_argument("--comm-range", type=int, help="also time limited communication with this range")
    p.add_argument("--env", action="store_true", help="also time TeamEnv.fast_step")
    p.add_argument("--quick", action="store_true", help="smoke run: 16 robots, 16 x 16, 5 steps")
    args = p.parse_args(argv)
    if args.quick:
        args.robots, args.total, args.size, args.steps, args.repeat = [1, 4], 16, 16, 5, 1
    return args


def _time(step, actions) -> float:
    step(actions[0])  # warm-up (compilation, first allocation)
    t0 = time.perf_counter()
    for a in actions[1:]:
        step(a)
    return time.perf_counter() - t0


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    info = machine_info()
    print(format_info(info))
    n, S = args.total, args.size
    print(f"settings: {n} robots, {S}x{S} random maps (density 0.2), {args.steps} timed steps, "
          f"{args.threads} torch thread(s), random moves")
    gen = torch.Generator().manual_seed(0)
    actions = torch.randint(0, 4, (args.steps + 1, n), generator=gen)
    print(f"{'world':<34}{'B':>6}{'K':>4}{'fused':>7}{'robot-steps/s':>16}{'ms/step':>10}{'x world':>9}")
    rows = [("World (one robot per row)", None, None), ("World step + outcome", None, "outcome")]
    for K in args.robots:
        if n % K:
            continue
        rows.append(("TeamWorld", K, None))
        if args.comm_range is not None and K > 1:
            rows.append((f"TeamWorld comm_range={args.comm_range}", K, args.comm_range))

    def make(K, comm, fused):
        """A fresh world of the row (the same maps and bases every time) and its step."""
        teams = n if K is None else n // K
        grids = RandomMaps(S, S, 0.2).sample(teams, torch.Generator().manual_seed(1))
        inside = torch.ones_like(grids)
        if K is None:
            w = World(n, S, S, device="cpu")
            w.reset(torch.arange(n), grids, inside, "bench", np.random.default_rng(0), torch.Generator())
            w.sense_after_reset(torch.arange(n))
            w.fused = w.fused and fused
            if comm != "outcome":
                return w.step

            def step(a):  # what an env step needs: the step and the episode ends
                w.step(a)
                return w.outcome()
            return step
        tw = TeamWorld(teams, K, S, S, device="cpu", comm_range=comm)
        tw.reset(torch.arange(teams), grids, inside, "bench", np.random.default_rng(0), torch.Generator())
        tw.world.fused = tw.world.fused and fused
        tw.fused_resolve = tw.fused_resolve and fused
        return tw.step

    setups = [(name, K, comm, fused) for name, K, comm in rows for fused in (True, False)]
    times: dict = {s: [] for s in setups}
    for _ in range(args.repeat):  # rows interleaved, each on a fresh world: drifts hit every row alike
        for s in setups:
            times[s].append(_time(make(*s[1:]), actions))
    median = {s: float(np.median(v)) for s, v in times.items()}
    for s in setups:
        name, K, comm, fused = s
        dt = median[s]
        ref = median[("World step + outcome", None, "outcome", fused)]
        teams = n if K is None else n // K
        print(f"{name:<34}{teams:>6}{'-' if K is None else K:>4}{'on' if fused else 'off':>7}{n * args.steps / dt:>16,.0f}"
              f"{1000 * dt / args.steps:>10.2f}{ref / dt:>9.2f}")
    if args.env:
        from permqn.envs.team import TeamEnv

        for K in args.robots:
            if n % K:
                continue
            env = TeamEnv(RandomMaps(S, S, 0.2), robots=K, batch_size=(n // K,), seed=0)
            env.reset()
            dt = _time(lambda a: env.fast_step(a.view(n // K, K)), actions)
            print(f"{'TeamEnv.fast_step (+observation)':<34}{n // K:>6}{K:>4}{'on':>7}{n * args.steps / dt:>16,.0f}"
                  f"{1000 * dt / args.steps:>10.2f}")


if __name__ == "__main__":
    main()
