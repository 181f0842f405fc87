"""Training throughput of the neural agent: env frames per second, learning included, old vs new.

    python bench/train_throughput.py [--frames 30000] [--threads 1] [--device cpu] [--no-write]
        [--configs docs/research/configs/dqn-v1.yaml configs/dqn.yaml docs/research/configs/dqn-fast-small.yaml]

The configs side by side in one run (same machine, same load; the first is the reference):

* ``docs/research/configs/dqn-v1.yaml`` -- the first recipe: 16 robots, 256 frames per batch, 4 updates of 128
  per batch (replay ratio 1/64 updates per frame), one-step targets;
* ``configs/dqn.yaml`` -- the shipped recipe: 64 robots, 1024 frames per batch, replay ratio 1/256
  (and the learning rate decay, which costs nothing);
* ``docs/research/configs/dqn-fast-small.yaml`` -- 64 robots, replay ratio 1/64, a 4x cheaper network.

For each: env only (batched steps, random actions), collection (torchrl Collector with the full
policy: CNN, epsilon-greedy, memory module), the time of one gradient update (DQNLoss and
:class:`permqn.learners.dqn.FusedDQNLoss`, the one-forward variant), and the whole training loop
(``permqn.learners.dqn.train``: collection + replay writes + updates). The split (ms per env frame
for collection, ms per frame for learning = update time x replay ratio) says what remains once the
env is fast. Rewrites the "throughput" block of the "## Neural" section of docs/research/results.md.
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

RESULTS = ROOT / "docs" / "research" / "results.md"


def publish(name: str, text: str, write: bool = True) -> None:
    """Print a results block and, unless ``write`` is False (``--no-write``), put it in docs/research/results.md."""
    print(text)
    if write:
        write_block(name, text)


def write_block(name: str, text: str, path: Path = RESULTS) -> None:
    """Replace (or append) the block ``<!-- neural:NAME -->...<!-- /neural:NAME -->`` inside the
    ``## Neural`` section of docs/research/results.md, creating the section at the end if needed (other
    sections, e.g. ``## Tabular``, are left untouched)."""
    doc = path.read_text() if path.exists() else "# Results\n"
    if "\n## Neural" not in "\n" + doc:
        doc = doc.rstrip("\n") + "\n\n## Neural\n\nWritten by bench/train_throughput.py and bench/ablation_dqn.py " \
              "(and the shipped model's evaluation, see docs/research/neural.md).\n"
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


CONFIGS = ["docs/research/configs/dqn-v1.yaml", "configs/dqn.yaml", "docs/research/configs/dqn-fast-small.yaml"]


def measure(config: str, frames: int, threads: int, device: str) -> dict:
    """Env, collection, update and whole-loop timings of one config file."""
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.modules import EGreedyModule

    from permqn.learners import dqn
    from permqn.common.config import load_config
    from permqn.envs.coverage import make_env
    from permqn.common.logging import RunLogger

    common = [f"dqn.threads={threads}", "logging.progress=false", f"device={device}"]
    cfg = load_config(ROOT / config, common)
    env = make_env(cfg.env, cfg.reward, seed=0, device=device)
    td = env.reset()
    steps = max(20, 3200 // env.B)
    t0 = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 4, (env.B,), device=device)
        td = env.step_and_maybe_reset(td)[1]
    env_ms = 1e3 * (time.perf_counter() - t0) / (steps * env.B)

    learner = dqn.build_learner(cfg, env, device)
    eg = EGreedyModule(env.full_action_spec_unbatched["action"], 0.5, 0.5, 10).to(device)
    mm = dqn.make_memory_module(cfg, env.B, env.channel_names)
    policy = TensorDictSequential(dqn.make_actor(learner.qnet, env), eg, dqn.InitFlag(), mm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        col = Collector(env, policy, frames_per_batch=cfg.dqn.frames_per_batch, total_frames=-1, device=device,
                        auto_register_policy_transforms=False)
    it = iter(col)
    rb, kind = dqn.make_replay_buffer(cfg.replay, seed=0)
    rb.extend(dqn.transitions(next(it).cpu(), cfg.replay, kind, cfg.dqn.n_step, cfg.dqn.gamma))
    n_batches = max(2, 6000 // cfg.dqn.frames_per_batch)
    t0 = time.perf_counter()
    t_ext = 0.0
    for _ in range(n_batches):
        data = next(it)
        te = time.perf_counter()
        rb.extend(dqn.transitions(data.cpu(), cfg.replay, kind, cfg.dqn.n_step, cfg.dqn.gamma))
        t_ext += time.perf_counter() - te
    collect_ms = 1e3 * (time.perf_counter() - t0) / (n_batches * cfg.dqn.frames_per_batch)
    extend_ms = 1e3 * t_ext / (n_batches * cfg.dqn.frames_per_batch)
    col.shutdown()

    update_ms = {}
    for fused in (False, True):
        lcfg = load_config(ROOT / config, common + [f"dqn.fused_forward={str(fused).lower()}"])
        lrn = dqn.build_learner(lcfg, env, device)
        n_up = 12
        for i in range(n_up + 2):
            if i == 2:
                t0 = time.perf_counter()
            dqn.learner_update(lrn, rb.sample().to(device))
        update_ms["fused" if fused else "torchrl"] = 1e3 * (time.perf_counter() - t0) / n_up

    warm = cfg.dqn.warmup_frames
    over = common + [f"train.total_frames={frames + warm}", "train.eval_every=0", "dqn.eval_random=[]",
                                 "train.checkpoint_every=0"]
    tcfg = load_config(ROOT / config, over)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        dqn.train(tcfg, Path(tmp), RunLogger(Path(tmp), "bench", enabled=False))
        wall = time.perf_counter() - t0
    d = cfg.dqn
    ratio = d.replay_ratio if d.replay_ratio > 0 else d.updates_per_batch / d.frames_per_batch
    return {"cfg": cfg, "env_ms": env_ms, "collect_ms": collect_ms, "extend_ms": extend_ms, "update_ms": update_ms,
            "ratio": ratio, "train_fps": (frames + warm) / wall, "wall": wall, "frames": frames + warm}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30000, help="frames after warm-up of each training measurement")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--configs", nargs="+", default=CONFIGS, help="config files; the first is the reference")
    p.add_argument("--no-write", action="store_true", help="print only, do not touch docs/research/results.md")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = {c: measure(c, args.frames, args.threads, args.device) for c in args.configs}
    load = os.getloadavg()[0]
    dev = args.device if args.device == "cpu" else torch.cuda.get_device_name(0)
    lines = [f"### Training throughput ({dev})", "",
             f"`python bench/train_throughput.py --frames {args.frames} --threads {args.threads} --device {args.device} "
             f"--configs {' '.join(args.configs)}` on "
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores shared with other work (load "
             f"average at the end: {load:.1f}), torch {torch.__version__}, {args.threads} torch thread(s). The "
             "configs are measured in the same run, one after the other; the training figure includes the warm-up frames (no updates). Milliseconds are per env frame unless said otherwise; "
             "\"learning per frame\" = update time x replay ratio.", "",
             "| config | robots | network | frames/batch | replay ratio (updates/frame) | samples/frame | n-step | env only | "
             "collection (incl. env) | replay write | one update, DQNLoss / fused (ms) | learning per frame | "
             "**training env frames/s** |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, r in rows.items():
        c = r["cfg"]
        u = r["update_ms"]
        lines.append(
            f"| {name} | {c.env.batch_size} | {c.dqn.channels} + {c.dqn.hidden} | {c.dqn.frames_per_batch} | 1/{1 / r['ratio']:.0f} | "
            f"{r['ratio'] * c.replay.batch_size:.2f} | {c.dqn.n_step} | {r['env_ms']:.3f} | {r['collect_ms']:.3f} | "
            f"{r['extend_ms']:.3f} | {u['torchrl']:.1f} / {u['fused']:.1f} | {u['torchrl'] * r['ratio']:.3f} | "
            f"**{r['train_fps']:,.0f}** ({r['frames']:,} frames in {r['wall']:.0f} s) |")
    names = list(rows)
    a = rows[names[0]]
    lines.append("")
    for name in names[1:]:
        b = rows[name]
        rest_ms = b["collect_ms"] - b["env_ms"] + b["update_ms"]["torchrl"] * b["ratio"]
        lines.append(f"* `{name}`: **{b['train_fps'] / a['train_fps']:.1f}x** the training frames/s of `{names[0]}`; "
                     f"with a free env (collection minus env, plus learning) {rest_ms:.3f} ms per frame remain, i.e. "
                     f"at most ~{1e3 / max(rest_ms, 1e-9):,.0f} frames/s from the policy and learner side.")
    lines += ["", "The fused forward (`dqn.fused_forward`: one online forward over observation and next observation, "
              f"the same loss) took {a['update_ms']['fused'] / a['update_ms']['torchrl']:.2f}x the time of torchrl's "
              "DQNLoss per update here (it saves a forward call but computes the conv weight gradient over the "
              "doubled batch)."]
    publish("throughput", "\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
