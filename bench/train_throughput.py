"""Training throughput of the neural agent on CPU: env steps per second, learning included.

    python bench/train_throughput.py [--frames 20000] [--threads 1] [--no-write]

Measures, with configs/dqn.yaml (16 robots on mixed 16-48 maps):
  * env only: batched env steps with random actions;
  * collection: the torchrl Collector with the full policy (CNN, epsilon-greedy, memory module);
  * training: the whole loop of permqn.agents.dqn.train (collection + replay writes + 4 updates of
    128 per 256 frames), i.e. env steps/s including learning.
and rewrites the "throughput" block of the "## Neural" section of docs/results.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

RESULTS = ROOT / "docs" / "results.md"


def publish(name: str, text: str, write: bool = True) -> None:
    """Print a results block and, unless ``write`` is False (``--no-write``), put it in docs/results.md."""
    print(text)
    if write:
        write_block(name, text)


def write_block(name: str, text: str, path: Path = RESULTS) -> None:
    """Replace (or append) the block ``<!-- neural:NAME -->...<!-- /neural:NAME -->`` inside the
    ``## Neural`` section of docs/results.md, creating the section at the end if needed (other
    sections, e.g. ``## Tabular``, are left untouched)."""
    doc = path.read_text() if path.exists() else "# Results\n"
    if "\n## Neural" not in "\n" + doc:
        doc = doc.rstrip("\n") + "\n\n## Neural\n\nWritten by bench/train_throughput.py and bench/ablation_dqn.py " \
              "(and the shipped model's evaluation, see docs/neural.md).\n"
    block = f"<!-- neural:{name} -->\n{text.strip()}\n<!-- /neural:{name} -->"
    pat = re.compile(rf"<!-- neural:{name} -->.*?<!-- /neural:{name} -->", re.S)
    if pat.search(doc):
        doc = pat.sub(lambda _: block, doc)
    else:
        start = doc.index("## Neural")
        nxt = doc.find("\n## ", start + 3)
        end = len(doc) if nxt < 0 else nxt
        doc = doc[:end].rstrip("\n") + "\n\n" + block + "\n" + doc[end:]
    path.write_text(doc if doc.endswith("\n") else doc + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000, help="frames of the training measurement")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-write", action="store_true", help="print only, do not touch docs/results.md")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.modules import EGreedyModule

    from permqn.agents import dqn
    from permqn.config import load_config
    from permqn.envs import make_env
    from permqn.logging import RunLogger

    cfg = load_config(ROOT / "configs/dqn.yaml", [f"dqn.threads={args.threads}", "logging.progress=false"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    td = env.reset()
    steps = 200
    t0 = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 4, (env.B,))
        td = env.step_and_maybe_reset(td)[1]
    env_fps = steps * env.B / (time.perf_counter() - t0)

    learner = dqn.build_learner(cfg, env)
    eg = EGreedyModule(env.full_action_spec_unbatched["action"], 0.5, 0.5, 10)
    mm = dqn.make_memory_module(cfg, env.B, env.channel_names)
    policy = TensorDictSequential(dqn.make_actor(learner.qnet, env), eg, dqn._InitFlag(), mm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        col = Collector(env, policy, frames_per_batch=cfg.dqn.frames_per_batch, total_frames=-1,
                        auto_register_policy_transforms=False)
    it = iter(col)
    next(it)
    n_batches = max(2, 5000 // cfg.dqn.frames_per_batch)
    t0 = time.perf_counter()
    for _ in range(n_batches):
        next(it)
    collect_fps = n_batches * cfg.dqn.frames_per_batch / (time.perf_counter() - t0)
    col.shutdown()

    warm = cfg.dqn.warmup_frames
    over = [f"train.total_frames={args.frames + warm}", "train.eval_every=0", "dqn.eval_random=[]",
            "train.checkpoint_every=0", f"dqn.threads={args.threads}", "logging.progress=false"]
    tcfg = load_config(ROOT / "configs/dqn.yaml", over)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        dqn.train(tcfg, Path(tmp), RunLogger(Path(tmp), "bench", enabled=False))
        wall = time.perf_counter() - t0
    train_fps = (args.frames + warm) / wall
    upd = cfg.dqn.updates_per_batch
    text = f"""### Training throughput (CPU)

`python bench/train_throughput.py --frames {args.frames} --threads {args.threads}` on
{platform.processor() or platform.machine()}, {os.cpu_count()} cores shared with other work, torch
{torch.__version__}, {args.threads} torch thread(s); configs/dqn.yaml ({env.B} robots, maps 16-48,
CNN {cfg.dqn.channels} + {cfg.dqn.hidden}, {upd} updates of {cfg.replay.batch_size} per
{cfg.dqn.frames_per_batch} frames).

| measurement | env steps/s |
| --- | ---: |
| env only (random actions) | {env_fps:,.0f} |
| collection (Collector + CNN policy + epsilon-greedy + memory module) | {collect_fps:,.0f} |
| **training: collection + replay ({cfg.replay.sampler} sampler) + learning** ({args.frames + warm:,} frames, {warm:,} warm-up, wall {wall:.0f} s) | **{train_fps:,.0f}** |

More than one torch thread is slower on this shared 2-core machine (thread contention); the
default config sets `dqn.threads: 1`. The numbers depend heavily on what else runs on the
machine (load average at the end of this measurement: {os.getloadavg()[0]:.1f})."""
    publish("throughput", text, write=not args.no_write)


if __name__ == "__main__":
    main()
