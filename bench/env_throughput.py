"""Robot-steps per second of the batched ``CoverageEnv`` against one-robot numpy loops; reset and B = 1 times.

    python bench/env_throughput.py --guide --threads 1   # full run (several minutes on 2 CPU cores)
    python bench/env_throughput.py --threads 1 --guide --batch 1 64 1024 4096 \
        --big-map permqn/data/maps/Berlin_1_256.map --cnn permqn/data/models/cnn-default.pt permqn/data/models/window-es.pt permqn/data/models/cnn-dqn.pt \
        --out docs/research/bench-env.txt                        # the README's table
    python bench/env_throughput.py --quick --guide       # CI smoke: small maps/batches, a few steps
    python bench/env_throughput.py --maps 32 --batch 1024 --device cpu --steps 50 --threads 1

Besides the step table it prints the reset time at ``--reset-batch`` robots on ``--reset-map`` maps and,
with ``--big-map``, one full single-robot episode of ``eval.py``'s path (frontier, and the CNN of
``--cnn`` when given) against the plain-Python frontier loop of ``bench/frontier_loop.py`` (a
breadth-first search at every step) on the same map and start.

A robot-step is one robot taking one action, so the torch rate is ``B * env.step calls / s``. For
every (device, map size, batch) the env gets random maps (``RandomMaps``, obstacle density 0.2),
is reset (reset time is reported but not counted), and is stepped with pre-generated random
actions, first through the public ``env.step`` (torchrl's spec checks and ``"next"`` nesting are real
cost) and then through the raw ``env._step``. Both reuse one input TensorDict whose ``"next"`` each
step replaces, so the previous step's output is freed (as in a collector's loop or
``td = step_mdp(env.step(td))``): keeping every step's 2.6 MB of output alive instead (a list of
TensorDicts, this bench until 2026-12-16) makes every step's allocation fresh pages, about 0.3 ms a
step at B = 1024. The numpy reference (``tests/numpy_reference.py``,
one robot per object, Python loop over robots) and the lean numpy loop (``bench/lean_numpy.py``: move,
bump, sensor, visited, a 5-channel full-map observation; the strongest simple alternative) step copies
of a few of the same maps; their rate
does not depend on B (one robot at a time), so for large B only a subset of robots is timed and
the rate is the measured robot-steps / s (the table says how many robots and steps were timed).
The numpy reference computes no reward; the torch env does (so the ratio slightly favours numpy).

Observation bytes per robot-step is the uint8 ``"observation"`` tensor written for one robot; the
"implied bandwidth" is that times the torch rate (a lower bound on memory traffic: the env also
reads maps and writes float intermediates).
"""

from __future__ import annotations

import argparse
import os
import time

import common  # noqa: F401  (puts the repository root on sys.path)
from common import format_info, machine_info, table

import sys
from pathlib import Path
import torch
from tensordict import TensorDict

from bench.frontier_loop import run_frontier
from bench.lean_numpy import LeanRobot
sys.path.insert(0, str(common.ROOT / "tests"))  # the numpy reference is the tests' oracle: tests/numpy_reference.py
from numpy_reference import from_env  # noqa: E402
from permqn.envs.coverage import CoverageEnv
from permqn.common.maps import RandomMaps
from permqn.world import kernels


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small counts, for a CI smoke run")
    p.add_argument("--maps", type=int, nargs="+", default=None, help="square map sides (default 32 128)")
    p.add_argument("--batch", type=int, nargs="+", default=None, help="batch sizes (default 1 64 1024 4096)")
    p.add_argument("--steps", type=int, default=None,
                   help="most env.step calls timed per configuration (default 40; also bounded by --seconds)")
    p.add_argument("--seconds", type=float, default=None,
                   help="time budget per timed loop; a loop stops after this once it has 3 steps (default 2)")
    p.add_argument("--device", nargs="+", default=None,
                   help="devices (default: cpu, and cuda when torch.cuda.is_available())")
    p.add_argument("--numpy-envs", type=int, default=8, help="most robots of the numpy reference timed")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--density", type=float, default=0.2, help="obstacle density of the random maps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=str, default=None, help="also write the report to this file")
    p.add_argument("--guide", action="store_true",
                   help="also time the env with obs_guide=True (the guide channel) side by side")
    p.add_argument("--reset-batch", type=int, default=None, help="robots of the reset timing (default 4096)")
    p.add_argument("--reset-map", type=int, default=None, help="map side of the reset timing (default 128)")
    p.add_argument("--big-map", type=str, default=None,
                   help="map file of the single-robot episode timing (default: none; e.g. "
                        "permqn/data/maps/Berlin_1_256.map)")
    p.add_argument("--cnn", type=str, nargs="+", default=None,
                   help="checkpoints for the single-robot CNN timing (each one episode)")
    args = p.parse_args(argv)
    if args.quick:
        args.maps = args.maps or [16]
        args.batch = args.batch or [1, 8]
        args.steps = args.steps or 5
        args.seconds = args.seconds or 0.5
        args.numpy_envs = min(args.numpy_envs, 2)
        args.reset_batch = args.reset_batch or 64
        args.reset_map = args.reset_map or 32
    args.reset_batch = args.reset_batch or 4096
    args.reset_map = args.reset_map or 128
    args.maps = args.maps or [32, 128]
    args.batch = args.batch or [1, 64, 1024, 4096]
    args.steps = args.steps or 40
    args.seconds = args.seconds or 2.0
    if args.device is None:
        args.device = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    return args


#: Timed rounds per measurement, torch and numpy interleaved; each reports its best round (under
#: load from other jobs the fastest round is the least disturbed one).
ROUNDS = 3


def timed_loop(step_fn, max_steps: int, seconds: float, sync) -> tuple[int, float, float]:
    """Call ``step_fn(i)`` up to ``max_steps`` times, stopping after ``seconds`` (at least 3 calls);
    returns the calls, the wall seconds and the CPU seconds of this process."""
    sync()
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    while n < max_steps:
        step_fn(n)
        n += 1
        if n >= 3 and time.perf_counter() - t0 > seconds:
            break
    sync()
    return n, time.perf_counter() - t0, time.process_time() - c0


def best(results: list[dict]) -> dict:
    """Per key, the highest rate over the rounds (other keys from the first round)."""
    out = dict(results[0])
    for key in out:
        if key.endswith("rate"):
            out[key] = max(r[key] for r in results)
    return out


def bench_torch(env: CoverageEnv, args, sync) -> dict:
    B, dev = env.B, env.device
    g = torch.Generator(device="cpu").manual_seed(args.seed)
    n_pre = args.steps + 2
    actions = torch.randint(0, 4, (n_pre, B), generator=g).to(dev)
    # One input TensorDict, its "next" replaced by every step (the previous step's output is freed, as
    # in a collector's loop, which copies each step into its buffer, or td = step_mdp(env.step(td)))
    td = TensorDict({"action": actions[-1]}, batch_size=[B], device=dev)

    def step(i):
        td.set("action", actions[i])
        env.step(td)

    step(-1)  # warm-up (allocator, first-call paths)
    step(-2)
    n_pub, t_pub, c_pub = timed_loop(step, args.steps, args.seconds, sync)
    out = env._step(td)
    n_raw, t_raw, _ = timed_loop(lambda i: env._step(td.set("action", actions[i])), args.steps, args.seconds, sync)
    td_bytes = sum(v.numel() * v.element_size() for v in out.values(True, True)) / B
    obs = out["observation"]
    return dict(
        step_rate=B * n_pub / t_pub, raw_rate=B * n_raw / t_raw, cpu_rate=B * n_pub / max(c_pub, 1e-9),
        n_steps=n_pub,
        obs_bytes=obs.numel() * obs.element_size() / B, td_bytes=td_bytes,
    )


def bench_numpy(env: CoverageEnv, args) -> dict:
    """One-env-at-a-time rate on copies of the first robots' maps (a Python loop over robots)."""
    n_envs = min(env.B, args.numpy_envs)
    refs = [from_env(env, b) for b in range(n_envs)]
    g = torch.Generator().manual_seed(args.seed + 1)
    actions = torch.randint(0, 4, (args.steps, n_envs), generator=g).tolist()
    for ref in refs:
        ref.step(0)  # warm-up

    def step_all(i):
        for ref, a in zip(refs, actions[i]):
            ref.step(a)

    n, t, _ = timed_loop(step_all, args.steps, args.seconds, lambda: None)
    return dict(rate=n_envs * n / t, n_envs=n_envs, n_steps=n)


def bench_lean(env: CoverageEnv, args) -> dict:
    """The lean one-robot numpy loop (bench/lean_numpy.py) on copies of the first robots' maps."""
    n_envs = min(env.B, args.numpy_envs)
    robots = [LeanRobot(env.true_map[b].cpu().numpy(), tuple(env.base[b].tolist()), env.sensor_range)
              for b in range(n_envs)]
    g = torch.Generator().manual_seed(args.seed + 2)
    n_act = max(args.steps, 200)
    actions = torch.randint(0, 4, (n_act, n_envs), generator=g).tolist()

    def step_all(i):
        for robot, a in zip(robots, actions[i % n_act]):
            robot.step(a)

    n, t, c = timed_loop(step_all, n_act, args.seconds, lambda: None)
    return dict(rate=n_envs * n / t, cpu_rate=n_envs * n / max(c, 1e-9), n_envs=n_envs, n_steps=n)


def bench_reset(args, dev: str, sync, threads: int) -> dict:
    """Seconds of ``env.reset()`` (new maps, bases, components, views) at the reset batch and map
    size, with ``threads`` torch threads (the reset's labelling threads follow that number)."""
    hw, B = args.reset_map, args.reset_batch
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        env = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(B,), seed=args.seed, device=dev)
        times, cpu = [], []
        for _ in range(3):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            env.reset()
            sync()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        RandomMaps(hw, hw, args.density).sample_with_inside(B, torch.Generator().manual_seed(0))
        t_maps = time.perf_counter() - t0
    finally:
        torch.set_num_threads(before)
    return dict(first=times[0], best=min(times[1:]), cpu=min(cpu[1:]), maps=t_maps)


def count_ops(env: CoverageEnv, steps: int = 10, seed: int = 0) -> float:
    """Torch ops dispatched per ``env.step`` (a TorchDispatchMode counts every aten call, views
    included): what bounds the step at small sizes, where each op costs a few µs of overhead."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Count.n += 1
            return func(*args, **(kwargs or {}))

    B = env.B
    g = torch.Generator().manual_seed(seed)
    tds = [TensorDict({"action": torch.randint(0, 4, (B,), generator=g).to(env.device)}, batch_size=[B],
                      device=env.device) for _ in range(steps)]
    env.step(tds[0])
    with Count():
        for td in tds:
            env.step(td)
    return Count.n / steps


def bench_big_map(args) -> list:
    """One single-robot episode on ``--big-map``: the plain frontier loop, eval's frontier, the CNN."""
    import numpy as np

    from permqn.planners import make_baseline
    from permqn.evaluation.episodes import evaluate_maps
    from permqn.common.maps import coverable_mask, load_map, pick_start

    path = args.big_map
    grid = load_map(path)
    # eval.py's env draws the base with numpy's default_rng(seed) (map 0 of the run: seed + 0).
    base = pick_start(grid, np.random.default_rng(args.seed))
    n_free = int(coverable_mask(grid, base).sum())
    t0, c0 = time.perf_counter(), time.process_time()
    loop = run_frontier(grid.tolist(), base, n_free)
    t_loop, c_loop = time.perf_counter() - t0, time.process_time() - c0
    rows = [["plain-Python frontier loop (BFS every step)", loop["steps"], f"{loop['visited'] / n_free:.3f}",
             f"{t_loop:.1f}", f"{c_loop:.1f}", "1.00", "1.00"]]

    def timed_eval(make_policy, env_kwargs=None):
        t0, c0 = time.perf_counter(), time.process_time()
        res, _ = evaluate_maps(make_policy, [path], episodes=1, seed=args.seed, env_kwargs=env_kwargs)
        return res["per_map"][0], time.perf_counter() - t0, time.process_time() - c0

    row, t, c = timed_eval(lambda env: make_baseline("frontier", env))
    rows.append(["eval.py --policy frontier", int(row["steps"]), f"{row['coverage']:.3f}", f"{t:.1f}", f"{c:.1f}",
                 f"{t / t_loop:.2f}", f"{c / c_loop:.2f}"])
    for cnn in args.cnn or []:
        from permqn.learners import checkpoint_policy

        env_kwargs, make_policy = checkpoint_policy(cnn)
        row, t, c = timed_eval(make_policy, env_kwargs)
        rows.append([f"eval.py --policy {cnn}", int(row["steps"]), f"{row['coverage']:.3f}", f"{t:.1f}",
                     f"{c:.1f}", f"{t / t_loop:.2f}", f"{c / c_loop:.2f}"])
    return rows


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.out:
        import contextlib
        import io

        buf = io.StringIO()

        class Tee(io.TextIOBase):
            def write(self, text):
                buf.write(text)
                return sys.__stdout__.write(text)

        with contextlib.redirect_stdout(Tee()):
            run(args)
        Path(args.out).write_text("\n".join(line for line in buf.getvalue().splitlines()
                                             if " | " not in line or "device" in line) + "\n")
        return
    run(args)


def run(args) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    print("# CoverageEnv throughput (robot-steps/s = B x env.step calls / s)")
    print(format_info(machine_info()))
    print(f"settings      : maps {args.maps} (RandomMaps, density {args.density}), batch {args.batch}, "
          f"devices {args.device}, <= {args.steps} steps or {args.seconds:g} s per timed loop, "
          f"numpy loops on <= {args.numpy_envs} robots, seed {args.seed}")
    print("env options   : CoverageEnv defaults (obs_crop 11, obs_scales (1, 3, 9), global view, "
          "sensor_range 1, reward on)\n")
    rows, cpu_rows = [], []
    obs_line = {}
    t_start = time.perf_counter()
    for dev in args.device:
        sync = (lambda: torch.cuda.synchronize()) if dev.startswith("cuda") else (lambda: None)
        for hw in args.maps:
            for B in args.batch:
                env = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(B,), seed=args.seed, device=dev)
                t0 = time.perf_counter()
                env.reset()
                sync()
                t_reset = time.perf_counter() - t0
                # The numpy rates are per robot (independent of B), but they are measured again next
                # to every torch measurement, in interleaved rounds, so that both see the same load.
                rounds = [(bench_torch(env, args, sync), bench_lean(env, args), bench_numpy(env, args))
                          for _ in range(ROUNDS)]
                res, lean, npr = (best([r[i] for r in rounds]) for i in range(3))
                tres = None
                if dev == "cpu" and env.world.fused:  # the same env through the torch ops, side by side
                    tenv = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(B,), seed=args.seed, device=dev)
                    kernels.set_enabled(tenv, False)
                    tenv.reset()
                    tres = best([bench_torch(tenv, args, sync) for _ in range(ROUNDS)])
                    del tenv
                obs_line[hw] = (res["obs_bytes"], res["td_bytes"])
                extra = []
                if args.guide:
                    genv = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(B,), seed=args.seed,
                                       device=dev, obs_guide=True)
                    genv.reset()
                    gres = best([bench_torch(genv, args, sync) for _ in range(ROUNDS)])
                    extra = [f"{gres['step_rate']:,.0f}", f"{gres['step_rate'] / res['step_rate']:.2f}"]
                    del genv
                rows.append([
                    dev, f"{hw}x{hw}", B, f"{res['step_rate']:,.0f}", f"{res['raw_rate']:,.0f}",
                    f"{lean['rate']:,.0f}", f"{res['step_rate'] / lean['rate']:.2f}",
                    f"{npr['rate']:,.0f}", f"{res['step_rate'] / npr['rate']:.2f}", res["n_steps"],
                    f"{npr['n_envs']}x{npr['n_steps']}", f"{t_reset:.2f}",
                    f"{res['obs_bytes'] * res['step_rate'] / 1e6:,.1f}",
                    f"{tres['step_rate']:,.0f}" if tres else "-",
                    f"{res['step_rate'] / tres['step_rate']:.2f}" if tres else "-", *extra,
                ])
                cpu_rows.append([f"{hw}x{hw}", dev, B, f"{res['cpu_rate']:,.0f}", f"{lean['cpu_rate']:,.0f}",
                                 f"{res['cpu_rate'] / lean['cpu_rate']:.2f}"])
                print(" | ".join(str(c) for c in rows[-1]), flush=True)
                del env
    print()
    print(table(rows, ["device", "map", "B", "steps/s torch", "steps/s _step", "steps/s lean", "ratio lean",
                       "steps/s numpy", "ratio numpy", "torch steps", "numpy robots x steps", "reset s",
                       "obs MB/s", "steps/s torch ops", "fused/torch ops"]
                + (["steps/s +guide", "guide/plain"] if args.guide else [])))
    print()
    print("the same env.step and lean loops in CPU seconds of this process (less disturbed by other jobs than wall time):")
    print(table(cpu_rows, ["map", "device", "B", "CPU steps/s torch", "CPU steps/s lean", "CPU ratio lean"]))
    print()
    for dev in args.device:
        for hw in args.maps:
            env = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(1024,), seed=args.seed, device=dev)
            env.reset()
            genv = CoverageEnv(RandomMaps(hw, hw, args.density), batch_size=(1,), seed=args.seed, device=dev,
                               obs_guide=True)
            genv.reset()
            print(f"torch ops per env.step ({dev}, {hw}x{hw}): {count_ops(env):.0f} at B = 1024 (default "
                  f"observation), {count_ops(genv):.0f} at B = 1 with the guide channel")
            del env, genv
    for hw, (ob, tb) in obs_line.items():
        print(f"{hw}x{hw}: observation {ob:,.0f} B per robot-step (uint8 [C, L, L]); the whole step "
              f"TensorDict of _step {tb:,.0f} B per robot-step")
    print("obs MB/s = observation bytes per robot-step x torch env.step rate (implied write bandwidth)")
    print("steps/s torch ops: the same env with the fused CPU kernels off (permqn.world.kernels.set_enabled: the "
          "world step, the observation, the guide, the reward terms and the read-outs as torch ops), in the same run; "
          "fused/torch ops = their ratio")
    print(f"every rate is the best of {ROUNDS} rounds, torch and numpy interleaved (other jobs share the machine)")
    print("steps/s lean: bench/lean_numpy.py, one robot at a time (move, bump, sensor, visited, 5-channel "
          "full-map observation); ratio lean = torch / lean. steps/s numpy: tests/numpy_reference.py (the "
          "full observation recomputed each step); ratio numpy = torch / numpy. Neither computes a reward.")
    if args.guide:
        print("steps/s +guide: the same env with obs_guide=True (random actions). On the CPU the guide is one compiled "
              "breadth-first search per robot that stops at the nearest target (permqn.world.kernels.nearest_moves); "
              "elsewhere a wavefront grown in a window around each robot.")
    print()
    for dev in args.device:
        sync = (lambda: torch.cuda.synchronize()) if dev.startswith("cuda") else (lambda: None)
        for threads in sorted({1, os.cpu_count() or 1}):
            r = bench_reset(args, dev, sync, threads)
            print(f"reset {dev}, {threads} thread(s): B = {args.reset_batch}, {args.reset_map}x{args.reset_map} "
                  f"RandomMaps: first reset {r['first']:.2f} s, then best of 2: {r['best']:.2f} s wall "
                  f"({r['cpu']:.2f} s CPU time of this process) (of which drawing the maps alone, "
                  f"RandomMaps.sample_with_inside: {r['maps']:.2f} s)")
    if args.big_map:
        print()
        print(f"single robot, one episode (budget 3 x n_free), {args.big_map}, seed {args.seed}, cpu:")
        print(table(bench_big_map(args), ["run", "steps", "coverage", "wall s", "CPU s", "x loop (wall)",
                                          "x loop (CPU)"]))
    print(f"total wall {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
