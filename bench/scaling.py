"""Throughput scaling of DQN collection over the backends of permqn.envs.collectors (learner excluded).

    python bench/scaling.py [--batches 60] [--rounds 3] [--workers 2] [--no-ray] [--no-eval] [--no-write]

With configs/dqn.yaml's policy (CNN, epsilon-greedy, trajectory memory and recall) and env (16
robots per worker on mixed 16-48 maps), measures frames/s of collection alone, in one run:

  * ``direct``: torchrl's Collector in this process (the baseline a user has today);
  * ``multi`` with 1 and ``--workers`` worker processes (torchrl's multi-process collector);
  * ``ray`` with 1 and ``--workers`` workers on a local Ray cluster started here (``num_cpus`` =
    ``--workers``), torchrl's RayCollector.

Every worker steps its own env of ``env.batch_size`` robots and collects ``dqn.frames_per_batch``
frames per batch, so N workers yield N times the frames of one per batch. A batch is collected,
the weights are sent to the workers (``update_policy_weights_()``, as the trainer does after
each update) and the next batch follows; the first two batches (start-up) are not timed.
Then (unless ``--no-eval``) times ``eval.py --workers 1`` against ``--workers N`` on the shipped
maps (``--eval-policy``, 3 episodes, seed 0) and checks that both JSONs are equal but for ``wall_s``.
Prints the tables and rewrites the ``scaling`` block of docs/research/scaling.md.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from bench.common import format_info, machine_info, table  # noqa: E402

DOC = ROOT / "docs" / "research" / "scaling.md"


def measure(backend: str, workers: int, batches: int, cfg) -> float:
    """Collection frames/s of ``backend`` with ``workers`` workers (``batches`` timed batches)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import EGreedyModule

    from permqn.learners import dqn
    from permqn.envs.collectors import WorkerMemoryRecall, as_rows, make_collector
    from permqn.envs.coverage import make_env

    env = make_env(cfg.env, cfg.reward, seed=cfg.seed)
    qnet = dqn.make_qnet(cfg, env.n_channels)
    mask_ch = dqn.obstacle_channel(cfg)
    egreedy = EGreedyModule(env.full_action_spec_unbatched["action"], eps_init=0.5, eps_end=0.5,
                            action_mask_key="action_mask" if mask_ch is not None else None)
    memory_module = dqn.make_memory_module(cfg, env.B, env.channel_names)
    key = f"bench-{backend}-{workers}"
    recall = memory_module if backend == "direct" else WorkerMemoryRecall(memory_module, key)
    modules = [dqn.ActionMask(mask_ch)] if mask_ch is not None else []
    policy = TensorDictSequential(*modules, dqn.make_actor(qnet, env), egreedy, dqn.InitFlag(), recall)
    if backend == "direct":
        fns = env
    else:
        fns = [functools.partial(dqn.worker_env, cfg.env, cfg.reward, cfg.seed + w * dqn.WORKER_SEED_STRIDE,
                                 "cpu", key, cfg.memory, list(env.channel_names)) for w in range(workers)]
    fpb = cfg.dqn.frames_per_batch * workers
    collector = make_collector(backend, fns, policy, frames_per_batch=fpb)
    try:
        it = iter(collector)
        for _ in range(2):
            next(it)
            collector.update_policy_weights_()
        frames = 0
        t0 = time.perf_counter()
        for _ in range(batches):
            frames += as_rows(next(it)).numel()
            collector.update_policy_weights_()
        return frames / (time.perf_counter() - t0)
    finally:
        collector.shutdown()


def eval_scaling(workers: int, policy: str, tmp: Path) -> list:
    """Rows ``[policy, workers, wall s, ratio, same JSON]`` of eval.py on the shipped maps, serial vs parallel."""
    import json
    import subprocess

    def strip(d):
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if not k.startswith("wall_s")}
        return [strip(x) for x in d] if isinstance(d, list) else d

    out, rows = {}, []
    for w in (1, workers):
        path = tmp / f"eval-{w}.json"
        cmd = [sys.executable, "eval.py", "--policy", policy, "--maps", "permqn/data/maps", "--episodes", "3",
               "--seed", "0", "--workers", str(w), "--json", str(path)]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        out[w] = strip(json.loads(path.read_text()))
        rows.append([policy, w, f"{wall:.1f}", f"{wall / float(rows[0][2]):.2f}x" if rows else "1.00x",
                     "yes" if out[w] == out[1] else "NO"])
    return rows


def write_block(text: str, path: Path = DOC) -> None:
    """Replace the ``<!-- scaling -->...<!-- /scaling -->`` block of docs/research/scaling.md."""
    doc = path.read_text()
    block = f"<!-- scaling -->\n{text.strip()}\n<!-- /scaling -->"
    pat = re.compile(r"<!-- scaling -->.*?<!-- /scaling -->", re.S)
    doc = pat.sub(lambda _: block, doc) if pat.search(doc) else doc.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(doc)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, default=60,
                   help="timed batches per measurement (with the fused env a batch takes ~0.1 s: fewer is noise)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each rate is the best round's")
    p.add_argument("--workers", type=int, default=2, help="workers of the parallel measurements")
    p.add_argument("--no-ray", action="store_true", help="skip the Ray measurement")
    p.add_argument("--no-eval", action="store_true", help="skip the parallel-evaluation timing")
    p.add_argument("--eval-policy", nargs="+", default=["frontier", "permqn/data/models/cnn-dqn.pt"],
                   help="policies of the parallel-evaluation timing (each serial, then parallel)")
    p.add_argument("--no-write", action="store_true", help="print only, do not touch docs/research/scaling.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from permqn.common.config import load_config

    cfg = load_config(ROOT / "configs/dqn.yaml", ["dqn.threads=1", "logging.progress=false"])
    runs = [("direct", 1), ("multi", 1), ("multi", args.workers)]
    ray = None
    if not args.no_ray:
        try:
            import ray
        except ImportError:
            print("Ray is not installed (pip install 'permqn[ray]'): skipping the ray row", file=sys.stderr)
    if ray is not None:
        ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
        runs += [("ray", 1), ("ray", args.workers)]
    rows, base, one = [], None, {}
    best: dict = {}
    try:
        # interleaved rounds, the best of each configuration: on a shared machine the fastest round
        # is the least disturbed one, and every configuration sees the same spells of load
        for r in range(args.rounds):
            for backend, workers in runs:
                fps = measure(backend, workers, args.batches, cfg)
                best[backend, workers] = max(best.get((backend, workers), 0.0), fps)
                print(f"round {r + 1}: {backend} x{workers}: {fps:,.0f} frames/s", file=sys.stderr)
    finally:
        if ray is not None:
            ray.shutdown()
    for backend, workers in runs:
        fps = best[backend, workers]
        base = fps if base is None else base
        one.setdefault(backend, fps)  # the backend's own one-worker rate (runs list it first)
        rows.append([backend, workers, workers * cfg.env.batch_size, f"{fps:,.0f}", f"{fps / base:.2f}x",
                     f"{fps / one[backend]:.2f}x"])
    load = os.getloadavg()[0]
    text = f"""`python bench/scaling.py --batches {args.batches} --rounds {args.rounds} --workers {args.workers}`: collection only
(learner excluded), configs/dqn.yaml ({cfg.env.batch_size} robots per worker, maps 16-48, CNN
{cfg.dqn.channels} + {cfg.dqn.hidden}, epsilon-greedy, trajectory memory), {cfg.dqn.frames_per_batch}
frames per worker per batch, weights sent after every batch, 1 torch thread per process; each rate
is the best of {args.rounds} interleaved rounds.

```
{format_info(machine_info())}
load average at the end : {load:.1f}
```

```
{table(rows, ["backend", "workers", "robots", "frames/s", "vs direct", "vs 1 worker"])}
```"""
    if not args.no_eval:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            erows = [row for policy in args.eval_policy for row in eval_scaling(args.workers, policy, Path(tmp))]
        text += f"""

Parallel evaluation: `python eval.py --policy POLICY --maps permqn/data/maps --episodes 3 --seed 0
--workers W` (whole command, start-up included; maps are the unit of work, Berlin_1_256 the largest):

```
{table(erows, ["policy", "workers", "wall s", "vs 1 worker", "same JSON"])}
```"""
    print(text)
    if not args.no_write:
        write_block(text)


if __name__ == "__main__":
    main()
