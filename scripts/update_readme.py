"""Regenerate the results section of README.md (between the results markers).

    python scripts/update_readme.py            # reuse docs/eval/*.json where present
    python scripts/update_readme.py --rerun    # rerun every evaluation (about 30 min on 2 cores)

Each number comes from an eval.py JSON in docs/eval/ (seed 0), written by this script with the
command shown in the README; the benchmark table is bench/env_throughput.py's saved output
(docs/research/bench-env.txt, from `python bench/env_throughput.py --out docs/research/bench-env.txt`). Nothing in
the section is typed in by hand.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAPS = ["empty-32-32", "random-32-32-10", "random-32-32-20", "empty-64-64", "random-64-64-20", "lak307d"]
BIG = "Berlin_1_256"
MODEL = ROOT / "checkpoints" / "cnn-dqn.pt"
#: The learned explorer of issue 9 (configs/dqn-guided.yaml, docs/research/neural.md "Guide actions").
GUIDED = ROOT / "checkpoints" / "cnn-guided.pt"
#: The learned explorer trained on whole episodes (permqn.learners.window, docs/research/neural.md "Whole episodes").
WINDOW = ROOT / "checkpoints" / "window-es.pt"
#: The default learned explorer: the guide-restricted CNN distilled from WINDOW by DAgger.
DEFAULT = ROOT / "checkpoints" / "cnn-default.pt"
#: The classical planners every learned model is compared with.
PLANNERS = ("frontier", "warnsdorff", "boustrophedon")


RERUN = "--rerun" in sys.argv
EVAL_DIR = ROOT / "docs" / "eval"
#: Episodes per map of every policy in the comparison table: the same for all (honest comparison).
EPISODES = 3
#: Training episodes averaged for "coverage while training" of a tabular run.
LAST_EPISODES = 10


def policy_digest(policy: str) -> str | None:
    """SHA-256 of a checkpoint policy's file (None for a planner's name): a cached evaluation is
    reused only for the very checkpoint it was run with, not for a later file of the same name."""
    path = ROOT / policy
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def run_eval(policy: str, maps: list[str], episodes: int, extra: tuple = ()) -> dict:
    """eval.py's JSON for ``policy`` on ``maps`` (one file per map, cached in docs/eval/ with the
    checkpoint's digest, and rerun when the episodes or the checkpoint differ)."""
    from permqn.common.checkpoint import write_json

    digest = policy_digest(policy)
    rows = []
    for m in maps:
        tag = Path(policy).stem + "__" + m + "".join(extra).replace("--", "__").replace(" ", "")
        out = EVAL_DIR / f"{tag}.json"
        cached = json.loads(out.read_text()) if out.is_file() else None
        stale = cached is None or cached.get("episodes") != episodes or cached.get("policy_sha256") != digest
        if RERUN or stale:
            EVAL_DIR.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "eval.py", "--policy", policy, "--maps", f"permqn/data/maps/{m}.map",
                   "--episodes", str(episodes), "--seed", "0", "--json", str(out), *extra]
            subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
            write_json(out, {**json.loads(out.read_text()), "policy_sha256": digest})
        rows.append(json.loads(out.read_text()))
    per_map = [r["per_map"][0] for r in rows]
    agg = {k: (sum(r[k] for r in per_map if r[k] is not None) / max(1, sum(r[k] is not None for r in per_map)))
           for k in ("coverage", "steps_ratio")}
    return {"per_map": per_map, "aggregate": agg}


def env_state_mb(map_path: Path) -> float:
    """Bytes of one robot's env state on a map (the env's tensors: masks, codes, costs, pools), in MB."""
    import torch

    from permqn.common.checkpoint import read_checkpoint
    from permqn.envs.coverage import CoverageEnv

    kw = read_checkpoint(MODEL)["env_kwargs"]
    env = CoverageEnv(map_path, batch_size=(1,), obs_crop=kw["obs_crop"], obs_scales=tuple(kw["obs_scales"]),
                      obs_global=kw["obs_global"], obs_guide=kw.get("obs_guide", False))
    return sum(t.numel() * t.element_size() for t in env.state_tensors() if isinstance(t, torch.Tensor)) / 1e6


def bench_summary(text: str) -> str:
    """One paragraph on what bounds the env's throughput, with the numbers read off the bench output."""
    rows = {}
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 15 and f[0] == "cpu" and "x" in f[1] and f[2].isdigit():
            rows[(f[1], int(f[2]))] = f
    lines = text.splitlines()
    obs = next((line.split("observation ")[1].split(" B")[0] for line in lines
                if line.startswith("32x32: observation")), "?")
    reset = "; ".join(line.split(", ", 1)[1] for line in lines if line.startswith("reset cpu")) or None
    big = [line for line in lines if line.strip().startswith("eval.py --policy")]
    ops = next((line.split(": ", 1)[1] for line in lines if line.startswith("torch ops per env.step (cpu, 32x32)")),
               None)
    r = lambda m, b, i: rows[(m, b)][i] if (m, b) in rows else "?"  # noqa: E731

    def num(m, b, i):
        try:
            return float(r(m, b, i).replace(",", ""))
        except ValueError:
            return float("nan")

    miss = [m for m in ("32x32", "128x128") if not (num(m, 1024, 3) >= 500_000 and num(m, 1024, 6) >= 2.0)]
    status = "not met at " + " and ".join(miss) if miss else "met"
    out = (f"At B = 1024 the env makes {r('32x32', 1024, 3)} robot-steps/s on 32×32 and {r('128x128', 1024, 3)} "
           f"on 128×128, {r('32x32', 1024, 6)}× and {r('128x128', 1024, 6)}× the lean one-robot numpy loop of the same "
           "run (`bench/lean_numpy.py`: move, bump, sensor, visited, a 5-channel full-map observation; target at both "
           f"sizes: at least 2× and 500,000 steps/s: {status}). On the CPU the world step, the observation (its "
           "incremental update and the whole uint8 output), the reward terms, the read-outs and the guide run as "
           "compiled kernels (`permqn.world.kernels`, numba): "
           f"{r('32x32', 1024, 14)}× and {r('128x128', 1024, 14)}× the rate of the same env through torch ops, and "
           f"{r('32x32', 1, 14)}× / {r('128x128', 1, 14)}× at B = 1. What bounds the rate now is memory: the "
           f"observation's {obs} bytes per robot-step are C × L crop rows copied from the rendered views (at "
           "128×128 about 80 cache lines per robot from a 30 KB segment, so it misses the caches), the count "
           "updates' scattered writes, and torchrl's step wrapping and the TensorDict packing "
           f"({ops or '?'} torch calls per step); the map size enters only through the memory these touch. With the "
           f"guide channel the rate is {r('32x32', 1024, 16)}× (32×32) and {r('128x128', 1024, 16)}× (128×128) the "
           "rate without it (target: at least 0.5×).")
    if reset:
        out += f" Reset: {reset}."
    if big:
        out += " Single robot on the 256×256 map (wall time relative to the plain-Python frontier loop with a " \
               "breadth-first search at every step; targets ≤ 3× for frontier, ≤ 6× for the CNN): " + "; ".join(
                   " ".join(line.split()[:3]) + f": {line.split()[-2]}× wall, {line.split()[-1]}× CPU time" for line in big) + "."
    return out + " Every rate is the best of 3 rounds, torch and numpy interleaved, measured side by side."


def model_parts(ckpt_path: Path) -> str:
    """What the shipped model uses, read off its checkpoint's config (not typed in)."""
    from permqn.common.checkpoint import read_checkpoint

    ckpt = read_checkpoint(ckpt_path)
    cfg = ckpt["config"]
    rp, env, rw, d, mem = cfg["replay"], cfg["env"], cfg["reward"], cfg["dqn"], cfg["memory"]
    imitation = "imitation" in ckpt  # trained by DAgger (permqn.learners.imitation): no replay, no reward
    replay = {"perm": "the paper's prioritized replay (Eqs 11-14)", "td": "TD-error prioritized replay",
              "uniform": "uniform replay (not the paper's prioritized replay)"}[rp["sampler"]] \
        if rp["enabled"] else "no replay"
    parts = [f"DAgger imitation of `{ckpt.get('teacher', 'known-map')}` (no replay, no reward, none of the "
             "paper's learning parts)"] if imitation else [replay]
    if env.get("obs_guide") and imitation:
        parts.append("the guide channel (ours)")
    elif env.get("obs_guide"):
        parts.append(f"the guide channel (ours)" + (f" with its distance shaping (scale {rw['guide_shaping']}, ours)"
                                                    if rw.get("guide_shaping") else ""))
    if d.get("eval_epsilon", 0) > 0:
        parts.append(f"the loop breaker (ours: a {d['eval_breaker']} move with probability {d['eval_epsilon']} "
                     "while stagnating)")
    if d.get("mask_known_obstacles"):
        parts.append("masking of moves into known obstacles (ours)")
    if d.get("guide_actions"):
        parts.append("guide actions (ours: only the guide's moves are chosen from)")
    parts.append("the trajectory memory" if mem["enabled"] else "no trajectory memory")
    if not imitation:
        parts.append("the Eqs 8-10 energy-aware weights" if rw["energy_aware"] else "constant reward weights")
    return ", ".join(parts)


def window_parts(ckpt_path: Path) -> str:
    """What the window model uses and how it was trained, read off its checkpoint (not typed in)."""
    from permqn.common.checkpoint import read_checkpoint
    from permqn.learners import window

    ckpt = read_checkpoint(ckpt_path)
    R, t = int(ckpt["radius"]), ckpt["train"]
    n = window.n_weights(R, bool(ckpt["far"]))
    return (f"a linear scorer over the {2 * R + 1}×{2 * R + 1} egocentric window of the robot's known map around "
            f"each candidate move ({n} weights: one per window cell, mirrored, and cell class, and one for keeping "
            "the heading" + (", in two blocks: the adjacent open cells, and the first moves of the shortest known "
                             "paths to the nearest open cell when none is adjacent" if ckpt["far"] else "") +
            f"), fitted by evolution strategies to the mean steps_ratio of whole episodes ({t['generations']} "
            f"generations of {t['population']} antithetic pairs on {t['robots']} fresh generated maps each, "
            f"{t['size'][0]}-{t['size'][1]} cells a side, style `{t['style']}`, density {t['density'][0]}-"
            f"{t['density'][1]}; seed {t['seed']}; `bash scripts/train_window_model.sh`), starting from Warnsdorff's "
            "rule. None of the paper's parts (no Q-learning, replay, reward or trajectory memory); no network "
            "observation, no guide channel, no loop breaker; it reads only the robot's own known map. When no "
            "adjacent cell is open it moves along a shortest known path to the nearest open cell (frontier's "
            "candidates), so it always reaches the next target.")


def tabular_run(config: str, overrides: tuple = (), tag: str = "") -> dict:
    """``metrics.json`` of ``train.py --config configs/{config}.yaml [overrides]`` (seed 0), cached in
    docs/eval/ as ``{config}{tag}__metrics.json``."""
    out = EVAL_DIR / f"{config}{tag}__metrics.json"
    if RERUN or not out.is_file():
        import shutil
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "train.py", "--config", f"configs/{config}.yaml", "--run-dir",
                            tmp + "/run", "logging.progress=false", *overrides], cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL)
            EVAL_DIR.mkdir(parents=True, exist_ok=True)
            shutil.copy(tmp + "/run/metrics.json", out)
            shutil.copy(tmp + "/run/train_map.npy", EVAL_DIR / f"{config}{tag}__train_map.npy")
    return json.loads(out.read_text())


def training_coverage(metrics: dict) -> tuple[float, int]:
    """Mean coverage of the last training episodes (exploring, epsilon-greedy) and their number."""
    cov = metrics["training"]["episode_coverage"][-LAST_EPISODES:]
    return sum(cov) / len(cov), len(cov)


def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


def recipe_ablation_sentence() -> str:
    """What the ablation at the shipped recipe says of the paper's parts, read off
    bench/ablation_dqn_recipe.json (``bench/ablation_dqn.py --recipe``); empty without it."""
    path = ROOT / "bench" / "ablation_dqn_recipe.json"
    if not path.is_file():
        return ""
    rows = json.loads(path.read_text())["rows"]

    def mean(variant):
        vals = [r["steps_ratio"] for r in rows if r["variant"] == variant]
        return sum(vals) / len(vals) if vals else float("nan")

    seeds = len({r["seed"] for r in rows})
    frames = json.loads(path.read_text()).get("frames")
    return (f" At its recipe and budget ({frames:,} frames, {seeds} seeds, [docs/research/results.md](docs/research/results.md)) the paper's parts "
            f"are worth little: the paper's priority {mean('perm'):.3f} against uniform replay's {mean('uniform'):.3f}, "
            f"memory off {mean('memory_off'):.3f}, a plain reward {mean('plain_reward'):.3f}; without our guide shaping "
            f"{mean('shaping_off'):.3f}, without the guide {mean('guide_off'):.3f} (mean steps_ratio on four shipped maps).")


def main() -> None:
    lines = ["## Results", "",
             "Regenerated by `python scripts/update_readme.py` (eval.py, seed 0, energy budget 3 × n_free,",
             "random seeded bases). Maps: the shipped MovingAI maps.", ""]
    frontier = run_eval("frontier", MAPS, EPISODES)
    policies = [("frontier", frontier)] + [(n, run_eval(n, MAPS, EPISODES)) for n in PLANNERS[1:]]
    if DEFAULT.is_file():
        policies.append(("cnn-default", run_eval(str(DEFAULT.relative_to(ROOT)), MAPS, EPISODES)))
    if WINDOW.is_file():
        policies.append(("window-es", run_eval(str(WINDOW.relative_to(ROOT)), MAPS, EPISODES)))
    if GUIDED.is_file():
        policies.append(("cnn-guided", run_eval(str(GUIDED.relative_to(ROOT)), MAPS, EPISODES)))
    if MODEL.is_file():
        policies.append(("cnn-dqn", run_eval(str(MODEL.relative_to(ROOT)), MAPS, EPISODES)))
    policies.append(("known-map", run_eval("known-map", MAPS, EPISODES)))
    header = "| map | n_free | " + " | ".join(f"{n} coverage | {n} steps_ratio" for n, _ in policies) + " |"
    lines += [header, "| --- | --- |" + " --- | --- |" * len(policies)]
    for i, m in enumerate(MAPS):
        row = policies[0][1]["per_map"][i]
        cells = []
        for _, res in policies:
            r = res["per_map"][i]
            cells += [fmt(r["coverage"]), fmt(r["steps_ratio"])]
        lines.append(f"| {m} | {int(row['n_free'])} | " + " | ".join(cells) + " |")
    cells = []
    for _, res in policies:
        cells += [fmt(res["aggregate"]["coverage"]), fmt(res["aggregate"]["steps_ratio"])]
    lines.append("| **mean** | | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Every policy runs on the same maps, bases, budget and number of episodes ({EPISODES} per map). "
                 f"Commands: `python eval.py --policy POLICY --maps permqn/data/maps/{{map}}.map --episodes {EPISODES} "
                 "--seed 0` with POLICY = `frontier`, `warnsdorff`, `boustrophedon`, `permqn/data/models/cnn-default.pt`, "
                 "`permqn/data/models/window-es.pt`, "
                 "`permqn/data/models/cnn-guided.pt`, "
                 "`permqn/data/models/cnn-dqn.pt`, `known-map`. "
                 "`known-map` is the privileged lower anchor ([permqn/planners/reference.py](permqn/planners/reference.py)): the "
                 "nearest-unvisited-cell tour of a robot that is given the true map; it is no competitor, it shows "
                 "how much of the online planners' excess is the price of not knowing the map.")
    lines.append("")
    by = {n: r["aggregate"]["steps_ratio"] for n, r in policies}
    per = {n: [r["steps_ratio"] for r in res["per_map"]] for n, res in policies}
    best = min(PLANNERS, key=lambda n: by[n])
    for model in ("cnn-default", "window-es", "cnn-guided", "cnn-dqn"):
        if model not in by:
            continue
        worst = max(c / b for c, b in zip(per[model], per[best]))
        cov = min(r["coverage"] for r in dict(policies)[model]["per_map"])
        met = by[model] < by[best] and worst <= 1.02 and cov >= 1.0
        old = min(("frontier", "boustrophedon"), key=lambda n: by[n])
        lines += [f"Learned-explorer target (issue 9: mean steps_ratio below the best classical planner, no map "
                  f"more than 2% worse, coverage 1.000 on every map): {model} {fmt(by[model])} against {best}'s "
                  f"{fmt(by[best])} (worst map {worst:.3f}× it, lowest coverage {fmt(cov)}): "
                  f"**{'met' if met else 'not met'}**; against the better of the first two planners ({old}, "
                  f"{fmt(by[old])}, {by[model] / by[old]:.3f}× it; the issue aims at 0.95×): "
                  f"**{'met' if by[model] < by[old] else 'not met'}**. The known-map reference "
                  f"gets {fmt(by['known-map'])}." + (
                      " The margin over warnsdorff is smaller than the spread of the training seeds and of the "
                      "bases (three seeds and a second set of bases in [docs/research/neural.md](docs/research/neural.md), "
                      "\"Guide actions\"): the model is as good as the planner it imitates, not reliably "
                      "better." if model == "cnn-guided" else "") + (
                      " Three training seeds and the generated selection sets: [docs/research/neural.md](docs/research/neural.md), "
                      "\"Whole episodes\"." if model in ("window-es", "cnn-default") else ""), ""]
    if DEFAULT.is_file():
        lines += [f"What the default learned explorer `permqn/data/models/cnn-default.pt` uses (read off its config): "
                  f"{model_parts(DEFAULT)}. It is the neural mode's CNN over the robot's observation, choosing "
                  "among the guide's moves (the first moves of the shortest known paths to the nearest unknown or "
                  "unvisited cell), taught by `window-es` below (`bash scripts/train_default_model.sh` trains both). "
                  "No loop breaker.", ""]
    if WINDOW.is_file():
        lines += [f"What `permqn/data/models/window-es.pt` uses (read off its checkpoint): {window_parts(WINDOW)}", ""]
    if GUIDED.is_file():
        lines += [f"What `permqn/data/models/cnn-guided.pt` uses (read off its config): {model_parts(GUIDED)}. It chooses only "
                  "among the guide's moves (the first moves of the shortest known paths to the nearest unknown or "
                  "unvisited cell: frontier's candidates), so the planner proposes and the network picks; no DQN "
                  "fine-tuning (it made the model worse: [docs/research/neural.md](docs/research/neural.md), \"Guide actions\"). "
                  "No loop breaker.", ""]
    if MODEL.is_file():
        lines += [f"What the DQN `permqn/data/models/cnn-dqn.pt` (the paper's method with our additions, `configs/dqn.yaml`) uses (read off its config): "
                  f"{model_parts(MODEL)}. Its numbers are those of this combination, not of the paper's method alone."
                  + recipe_ablation_sentence(), ""]
    if MODEL.is_file():
        cnn = dict(policies)["cnn-dqn"]["aggregate"]
        met = cnn["coverage"] >= 0.95 and cnn["steps_ratio"] <= 2.0
        lines += [f"Neural targets (mean coverage >= 0.95 and mean steps_ratio <= 2.0 on these real maps, none seen in training, "
                  f"energy budget 3 × n_free): cnn-dqn mean coverage {fmt(cnn['coverage'])}, mean steps_ratio "
                  f"{fmt(cnn['steps_ratio'])}: **{'met' if met else 'not met'}**. The evaluated policy is the "
                  "Q-network plus its loop breaker (a guide move with probability 0.2 while stagnating); "
                  "`bench/loop_breaker.py` measures the share of steps the breaker takes and the network "
                  "alone ([docs/research/results.md](docs/research/results.md)).", ""]
        # 256x256, full budget (3 x n_free), one episode each.
        big_runs = [("cnn-dqn", str(MODEL.relative_to(ROOT)))]
        if GUIDED.is_file():
            big_runs.insert(0, ("cnn-guided", str(GUIDED.relative_to(ROOT))))
        if WINDOW.is_file():
            big_runs.insert(0, ("window-es", str(WINDOW.relative_to(ROOT))))
        if DEFAULT.is_file():
            big_runs.insert(0, ("cnn-default", str(DEFAULT.relative_to(ROOT))))
        big_runs += [(n, n) for n in PLANNERS]
        bigs = [(n, run_eval(p, [BIG], 1)["per_map"][0]) for n, p in big_runs]
        mb = env_state_mb(ROOT / "permqn" / "data" / "maps" / f"{BIG}.map")
        parts = "; ".join(f"{n} coverage {fmt(r['coverage'])}, steps_ratio {fmt(r['steps_ratio'])} ({r['wall_s']:.0f} s)"
                          for n, r in bigs)
        lines += [f"On {BIG} (256×256, {int(bigs[0][1]['n_free'])} coverable cells; never seen in training), one "
                  f"episode, energy budget 3 × n_free: {parts}. One env (one robot) on this map "
                  f"holds {mb:.2f} MB of state; the network input stays [21, 11, 11].", ""]
    plus = tabular_run("tabular-plus")
    t = plus["aggregate"]
    ftab = EVAL_DIR / "frontier__tabular-plus-map.json"
    if RERUN or not ftab.is_file():
        start = [str(v) for v in plus["training"]["start"]]
        cmd = [sys.executable, "eval.py", "--policy", "frontier", "--maps", str(EVAL_DIR / "tabular-plus__train_map.npy"),
               "--episodes", "1", "--seed", "0", "--json", str(ftab), "--start", *start]
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    f = json.loads(ftab.read_text())["aggregate"]
    plus_train, n_plus = training_coverage(plus)
    fid = tabular_run("tabular")
    fid_train, n_fid = training_coverage(fid)
    lighter = tabular_run("tabular", ("memory.replace=lighter",), "__memory-lighter")
    lighter_train, _ = training_coverage(lighter)
    lines += ["### Tabular PERM-QN", "",
              "A Q-table is tied to the map it was trained on (seed 0: its 16×16 random training map and base). "
              "Two numbers per run, since the paper does not say which its figures show: the coverage of the last "
              f"{LAST_EPISODES} training episodes (exploring, epsilon-greedy, with recalls) and that of the greedy "
              "evaluation of the final Q-table in `metrics.json`.", "",
              "| config | training: last episodes' coverage | greedy evaluation: coverage | steps_ratio |",
              "| --- | --- | --- | --- |",
              f"| `configs/tabular-plus.yaml` (ours; `make train`) | {fmt(plus_train)} | {fmt(t['coverage'])} | "
              f"{fmt(t['steps_ratio'])} |",
              f"| `configs/tabular.yaml` (paper fidelity: position state) | {fmt(fid_train)} | "
              f"{fmt(fid['aggregate']['coverage'])} | {fmt(fid['aggregate']['steps_ratio'])} |",
              f"| `configs/tabular.yaml` `memory.replace=lighter` (the memory keeps its heaviest trajectories) | "
              f"{fmt(lighter_train)} | {fmt(lighter['aggregate']['coverage'])} | {fmt(lighter['aggregate']['steps_ratio'])} |",
              f"| frontier, same map and base | | {fmt(f['coverage'])} | {fmt(f['steps_ratio'])} |", "",
              "`memory.replace` is the memory's full-capacity rule: `lowest` (SPEC section 4, the default: the "
              "lowest-weight trajectory is replaced) or `lighter` (only by a heavier trajectory).", ""]
    if fid_train >= 0.9 and fid_train - fid["aggregate"]["coverage"] > 0.2:
        lines += ["The fidelity config reaches high coverage while exploring, but its greedy policy over the position "
                  "state (one action per cell, whatever has been covered so far) falls into a loop early.", ""]
    lines += ["The ablations are in [docs/research/results.md](docs/research/results.md).", ""]
    bench = ROOT / "docs" / "bench-env.txt"
    if bench.is_file():
        text = bench.read_text()
        lines += ["### Env throughput", "",
                  "`python bench/env_throughput.py --threads 1 --guide --batch 1 64 1024 4096 --big-map "
                  "permqn/data/maps/Berlin_1_256.map --cnn permqn/data/models/cnn-default.pt permqn/data/models/window-es.pt permqn/data/models/cnn-dqn.pt "
                  "--out docs/research/bench-env.txt` (robot-steps per second, random "
                  "actions, torch `CoverageEnv` vs one-robot-at-a-time numpy loops, on the machine printed in the "
                  "header):", "",
                  "```", text.rstrip(), "```", ""]
        lines += [bench_summary(text), ""]
    lines += missions_section()
    lines += ["Ablations (tabular and neural) and the energy study: [docs/research/results.md](docs/research/results.md).", ""]
    readme = (ROOT / "README.md").read_text()
    readme = replace_block(readme, "<!-- results:begin -->", "<!-- results:end -->", "\n".join(lines))
    readme = replace_block(readme, "<!-- scaling-table -->", "<!-- /scaling-table -->", scaling_block())
    (ROOT / "README.md").write_text(readme)
    print("README.md results updated")


def replace_block(text: str, begin: str, end: str, body: str) -> str:
    head, rest = text.split(begin)
    _, tail = rest.split(end)
    return head + begin + "\n" + body.rstrip("\n") + "\n" + end + tail


def _mission_doc(doc: Path) -> tuple[str, list, str]:
    """``(regenerate line, table lines, targets line)`` of a table ``missions_study.py classical`` wrote."""
    text = doc.read_text().splitlines()
    regen = next((ln for ln in text if ln.startswith("Regenerate:")), "")
    table = []
    for ln in text[text.index(next(ln for ln in text if ln.startswith("| mission"))):]:
        if not ln.startswith("|"):
            break
        table.append(ln)
    targets = next((ln for ln in text if ln.startswith("Targets (issue 10)")), "")
    return regen, table, targets


def missions_section() -> list:
    """The mission table of ``scripts/missions_study.py classical`` (docs/research/missions-classical.md) and its
    pictures (``pictures``): copied from the files that script writes, never typed in."""
    doc = ROOT / "docs" / "missions-classical.md"
    if not doc.is_file():
        return []
    regen, table, targets = _mission_doc(doc)
    out = ["### Energy missions", "",
           "A `dock` action (4) ends a `return_to_base` episode at the base or starts a charge with `recharge`; "
           "`permqn.planners.safety.SafeReturn` wraps any policy and walks it home (and docks) when the energy left only "
           "just covers the known path home plus a margin. Rules, decisions, the dynamic-obstacle table and the "
           "paper's Fig. 3 study redone: [docs/missions.md](docs/missions.md). " + regen.replace("Regenerate:", "Table:"),
           "", *table, ""]
    if targets:
        out += [targets, ""]
    berlin = ROOT / "docs" / "missions-berlin.md"
    if berlin.is_file():  # the big shipped map, in a table of its own (CPU time)
        b_regen, b_table, b_targets = _mission_doc(berlin)
        out += ["The same missions on the shipped 256 x 256 map, `Berlin_1_256` "
                "([docs/research/missions-berlin.md](docs/research/missions-berlin.md); " + b_regen.replace("Regenerate: ", "") + "):",
                "", *b_table, ""]
        if b_targets:
            out += ["On `Berlin_1_256`: " + b_targets.split(". The shipped CNN")[0] + ".", ""]
    if (ROOT / "checkpoints" / "cnn-mission-guided.pt").is_file():
        from permqn.common.checkpoint import read_checkpoint

        members = read_checkpoint(ROOT / "checkpoints" / "cnn-mission-guided.pt").get("members") or []
        what = (f"an ensemble of {len(members)} CNN Q-networks of the neural mode (seeds "
                f"{', '.join(str(m['seed']) for m in members)}; the argmax of their mean output)" if members
                else "the CNN Q-network of the neural mode")
        out += ["What `cnn-mission-guided` uses (docs/missions.md, \"The guided mission model\"): " + what + " choosing "
                "among the guide's moves, the moves of a shortest known path home and the dock; each trained by DAgger "
                "imitation of warnsdorff + safe return (`bash scripts/train_mission_model.sh`), "
                "so none of the paper's learning parts (no reward, no replay, no trajectory memory); in these rows it "
                "acts alone unless `+ safe return` says otherwise. Energy-aware against constant weights (the paper's "
                "Fig. 3), tabular and DQN: the energy-aware weights do not beat constant ones at our budgets "
                "(docs/missions.md, studies (d) and (e)).", ""]
    if (ROOT / "docs" / "missions-paths.png").is_file():
        out += ["![missions](docs/research/missions-paths.png)", "",
                "Left: `random-32-32-20`, `return_to_base` at 1.0 × n_free, frontier + safe return, the path coloured "
                "by the battery, X where the shield turned the robot home. Right: `lak307d`, `recharge` at 0.5 × "
                "n_free per charge, the path coloured by the charge it was driven on "
                "(`python scripts/missions_study.py pictures`).", ""]
    if (ROOT / "docs" / "missions-paths-cnn-mission-guided.png").is_file():
        out += ["![learned missions](docs/research/missions-paths-cnn-mission-guided.png)", "",
                "The same two missions driven by the learned `cnn-mission-guided` alone (no shield): X where it "
                "turned home by itself (the start of each uninterrupted walk to the base; "
                "`python scripts/missions_study.py pictures --picture-policy cnn-mission-guided`).", ""]
    return out


def scaling_block() -> str:
    """README's scaling table: the block ``bench/scaling.py`` writes into docs/research/scaling.md."""
    import re

    doc = (ROOT / "docs" / "scaling.md").read_text()
    m = re.search(r"<!-- scaling -->\n(.*?)<!-- /scaling -->", doc, re.S)
    block = m.group(1).strip() if m else "(run `python bench/scaling.py`)"
    return ("Collection frames/s (learner excluded) and parallel evaluation, from `bench/scaling.py`'s block in "
            "[docs/research/scaling.md](docs/research/scaling.md) (which also says what to expect on more cores):\n\n" + block)


if __name__ == "__main__":
    main()
