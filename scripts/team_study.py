"""Regenerate the team tables of docs/teams.md (between the ``team-results:begin`` / ``end`` markers).

    python scripts/team_study.py           # reuse docs/eval/teams/*.json where they are current
    python scripts/team_study.py --rerun   # rerun every evaluation (about 15 min on 2 cores)
    python scripts/team_study.py --big     # also the 969 x 487 map (one robot and 16; about 20 min)

Every figure comes from an eval.py JSON cached in docs/eval/teams/ (seed 0, one episode per map).
A cached file is reused only for the very policy (the model's checkpoint file and the source files
that run it, or the team planners' source files: their SHA-256 is stored beside the results) and the
same command; otherwise
the evaluation is rerun. Every policy of a table runs on the same maps, bases, budget and episodes.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common.names import MODEL_DIR  # noqa: E402

OUT_DIR = ROOT / "docs" / "eval" / "teams"
DOC = ROOT / "docs" / "teams.md"
BEGIN, END = "<!-- team-results:begin -->", "<!-- team-results:end -->"
RERUN, BIG = "--rerun" in sys.argv, "--big" in sys.argv
#: The learned team first, then the baselines.
TEAM = "team-es"
POLICIES = [TEAM, "coordinated-frontier", "frontier-team"]
PLANNER_SOURCES = ["permqn/planners/team.py", "permqn/planners/classical.py", "permqn/planners/safety.py"]
MAPS = ["permqn/data/maps"]
BERLIN = ["permqn/data/maps/Berlin_1_256.map"]
SMALL = [f"permqn/data/maps/{m}.map" for m in ("empty-32-32", "empty-64-64", "lak307d", "random-32-32-10",
                                               "random-32-32-20", "random-64-64-20")]
SCALING = (2, 4, 8, 16)
MISSION = ["--return-to-base", "--safe-return", "--budget-factor", "0.25"]
BIG_MAP = ["--random", "487", "969", "0.2", "1"]


#: The source files that decide a model's moves, hashed with its checkpoint.
MODEL_SOURCES = {"team-es": ["permqn/learners/team_window.py", "permqn/learners/window.py", "permqn/planners/team.py",
                             "permqn/planners/safety.py"],
                 "window-es": ["permqn/learners/window.py"]}


def digest(policy: str) -> str:
    """SHA-256 of a model's checkpoint and the code that runs it, or of the team planners' sources."""
    path = MODEL_DIR / f"{policy}.pt"
    files = [path] + [ROOT / f for f in MODEL_SOURCES[policy]] if path.is_file() else [ROOT / f for f in PLANNER_SOURCES]
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()


def run(name: str, policy: str, args: list[str], robots: int | None) -> dict:
    """eval.py's JSON for ``policy`` with ``args`` (and ``--robots``), cached as ``NAME.json``."""
    from permqn.cli.eval import main as eval_main
    from permqn.common.checkpoint import write_json

    argv = ["--policy", policy, *args, "--episodes", "1", "--seed", "0"]
    if robots is not None:
        argv += ["--robots", str(robots)]
    out = OUT_DIR / f"{name}.json"
    cached = json.loads(out.read_text()) if out.is_file() else None
    if RERUN or cached is None or cached.get("policy_sha256") != digest(policy) or cached.get("argv") != argv:
        print(f"eval.py {' '.join(argv)}", file=sys.stderr, flush=True)
        OUT_DIR.mkdir(parents=True, exist_ok=True)
        eval_main(argv + ["--json", str(out)])
        write_json(out, {**json.loads(out.read_text()), "policy_sha256": digest(policy), "argv": argv})
        cached = json.loads(out.read_text())
    return cached


def fmt(v, digits=3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def k4_table() -> list[str]:
    res = {p: run(f"k4__{p}", p, ["--maps", *MAPS], 4) for p in POLICIES}
    rows = {p: {r["map"]: r for r in res[p]["per_map"]} for p in POLICIES}
    maps = list(rows[TEAM])
    head = "| map | n_free | " + " | ".join(f"`{p}` makespan | ratio | overlap" for p in POLICIES) + \
        f" | `{TEAM}` / `coordinated-frontier` makespan |"
    lines = [head, "| --- | ---: |" + " ---: | ---: | ---: |" * len(POLICIES) + " ---: |"]
    for m in maps:
        cells = [f"{rows[p][m]['makespan']:.0f} | {fmt(rows[p][m]['makespan_ratio'])} | {fmt(rows[p][m]['overlap'])}"
                 for p in POLICIES]
        rel = rows[TEAM][m]["makespan"] / rows["coordinated-frontier"][m]["makespan"]
        lines.append(f"| {m} | {rows[TEAM][m]['n_free']:.0f} | " + " | ".join(cells) + f" | {rel:.3f} |")
    agg = {p: res[p]["aggregate"] for p in POLICIES}
    rel_mean = sum(rows[TEAM][m]["makespan"] / rows["coordinated-frontier"][m]["makespan"] for m in maps) / len(maps)
    lines.append("| mean over maps | | " + " | ".join(
        f"{agg[p]['makespan']:.0f} | {fmt(agg[p]['makespan_ratio'])} | {fmt(agg[p]['overlap'])}" for p in POLICIES)
        + f" | {rel_mean:.3f} |")
    cov = {p: min(r["coverage"] for r in res[p]["per_map"]) for p in POLICIES}
    lines += ["", f"Mean makespan of `{TEAM}` / mean makespan of `coordinated-frontier`: "
              f"{agg[TEAM]['makespan'] / agg['coordinated-frontier']['makespan']:.3f}; mean makespan ratio "
              f"{fmt(agg[TEAM]['makespan_ratio'])} against {fmt(agg['coordinated-frontier']['makespan_ratio'])} "
              f"({agg[TEAM]['makespan_ratio'] / agg['coordinated-frontier']['makespan_ratio']:.3f}). Lowest coverage "
              "on any map: " + ", ".join(f"`{p}` {cov[p]:.3f}" for p in POLICIES) + ". Wall time of the whole run "
              "(seven maps): " + ", ".join(f"`{p}` {sum(r['wall_s'] for r in res[p]['per_map']):.0f} s"
                                          for p in POLICIES) + "."]
    return lines


def scaling_table() -> list[str]:
    lines = ["| K | policy | makespan | makespan_ratio | overlap | idle_share | robot_blocks | coverage | wall (s) |",
             "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    curves: dict = {p: [] for p in POLICIES}
    for K in SCALING:
        for p in POLICIES:
            name = f"k4__{p}" if K == 4 else f"berlin_k{K}__{p}"
            res = run(name, p, ["--maps", *(MAPS if K == 4 else BERLIN)], K)
            r = next(r for r in res["per_map"] if r["map"] == "Berlin_1_256")
            curves[p].append((K, r["makespan"], r["makespan_ratio"]))
            lines.append(f"| {K} | `{p}` | {r['makespan']:.0f} | {fmt(r['makespan_ratio'])} | {fmt(r['overlap'])} | "
                         f"{fmt(r['idle_share'])} | {r['robot_blocks']:.0f} | {fmt(r['coverage'])} | {r['wall_s']:.0f} |")
    plot_scaling(curves)
    return lines + ["", "![makespan and makespan ratio on Berlin_1_256 against K](teams-scaling.png)"]


def plot_scaling(curves: dict) -> None:
    """docs/teams-scaling.png: makespan (log) and makespan ratio against K on Berlin_1_256."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    for p, pts in curves.items():
        ks = [k for k, _, _ in pts]
        a.plot(ks, [m for _, m, _ in pts], marker="o", label=p)
        b.plot(ks, [r for _, _, r in pts], marker="o", label=p)
    for ax in (a, b):
        ax.set_xscale("log", base=2)
        ax.set_xticks(list(SCALING), [str(k) for k in SCALING])
        ax.set_xlabel("robots K")
        ax.grid(alpha=0.3)
    a.set_yscale("log")
    a.set_ylabel("makespan (steps)")
    b.set_ylabel("makespan ratio")
    b.axhline(1.3, color="grey", lw=0.8, ls="--")
    b.legend(fontsize=8)
    fig.suptitle("Berlin_1_256, one episode, seed 0, budget 3 x n_free per robot", fontsize=9)
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "teams-scaling.png", dpi=110)
    plt.close(fig)


def mission_table() -> list[str]:
    lines = ["| policy | returned (mean) | returned (lowest map) | coverage (mean) | largest battery use | success |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for p in POLICIES[:2]:
        res = run(f"mission__{p}", p, ["--maps", *SMALL, *MISSION], 4)
        per = res["per_map"]
        lines.append(f"| `{p}` | {fmt(res['aggregate']['returned'])} | {fmt(min(r['returned'] for r in per))} | "
                     f"{fmt(res['aggregate']['coverage'])} | {fmt(max(r['energy_used_max'] for r in per))} | "
                     f"{fmt(res['aggregate']['success'])} |")
    return lines


COMM_MAPS = [f"permqn/data/maps/{m}.map" for m in ("lak307d", "random-32-32-20", "random-64-64-20")]


def comm_table() -> list[str]:
    lines = ["| policy | communication | mean makespan | mean makespan_ratio | overlap | coverage |",
             "| --- | --- | ---: | ---: | ---: | ---: |"]
    for p in POLICIES[:2]:
        for comm in (None, 8):
            extra = [] if comm is None else ["--comm-range", str(comm)]
            res = run(f"comm{comm or 'full'}__{p}", p, ["--maps", *COMM_MAPS, *extra], 4)
            a = res["aggregate"]
            lines.append(f"| `{p}` | {'full' if comm is None else f'range {comm}'} | {a['makespan']:.0f} | "
                         f"{fmt(a['makespan_ratio'])} | {fmt(a['overlap'])} | {fmt(a['coverage'])} |")
    return lines


def big_table() -> list[str]:
    one = OUT_DIR / "big__window-es.json"
    team = OUT_DIR / "big__team-es.json"
    if BIG:
        run("big__window-es", "window-es", BIG_MAP, None)
        run("big__team-es", TEAM, BIG_MAP, 16)
    if not (one.is_file() and team.is_file()):
        return ["(not run: `python scripts/team_study.py --big`)"]
    a, b = json.loads(one.read_text())["per_map"][0], json.loads(team.read_text())["per_map"][0]
    return ["| robots | policy | makespan (steps) | makespan_ratio | overlap | coverage | wall (s) |",
            "| ---: | --- | ---: | ---: | ---: | ---: | ---: |",
            f"| 1 | `window-es` | {a['steps']:.0f} | {fmt(a['steps_ratio'])} | 0 | {fmt(a['coverage'])} | {a['wall_s']:.0f} |",
            f"| 16 | `{TEAM}` | {b['makespan']:.0f} | {fmt(b['makespan_ratio'])} | {fmt(b['overlap'])} | "
            f"{fmt(b['coverage'])} | {b['wall_s']:.0f} |", "",
            f"Sixteen robots' makespan is {b['makespan'] / a['steps']:.1%} of one robot's steps "
            f"({a['n_free']:.0f} coverable cells), in {b['wall_s'] / a['wall_s']:.2f} x its wall time."]


def curve_table() -> list[str]:
    """The shipped team model's training run, read off its checkpoint (held-out: 32 generated maps
    of each team size, never trained on)."""
    import torch

    ck = torch.load(MODEL_DIR / f"{TEAM}.pt", weights_only=True)
    t = ck["train"]
    def history(rows) -> list[str]:
        return ["| generation | train (that generation's maps) | held-out | seconds |", "| ---: | ---: | ---: | ---: |"] + [
            f"| {r['generation']} | {r['train']:.4f} | {r['holdout']:.4f} | {r['seconds']:.0f} |" for r in rows]

    def weights(params) -> str:
        return ", ".join(f"`{n}` {float(v):.3g}" for n, v in zip(ck["param_names"], params.tolist()))

    lines = [f"Trained by `python train.py --config team-es` (seed 0): held-out mean makespan ratio "
             f"{t['start_holdout']:.4f} at the start of ES (the best of the random search), then:", "",
             *history(ck["history"]), "", f"Its team weights: {weights(ck['params'])}."]
    for row in ck.get("by_robots", ()):
        if torch.equal(row["params"], ck["params"]):
            lines += ["", f"Teams of {row['min_robots']} robots or more read the same weights in `{row['units']}` units "
                      "(a `by_robots` row; no training of their own)."]
            continue
        e = ck["extend_train"]  # a row trained by an extending run (team.extend)
        lines += ["", f"Teams of {row['min_robots']} robots or more use weights of their own, trained by ES with "
                  f"`team.extend` (team sizes {', '.join(map(str, e['robots']))}, `{row['units']}` units): held-out "
                  f"mean makespan ratio {e['start_holdout']:.4f} at the start, then:", "",
                  *history(ck["extend_history"]), "", f"Their team weights: {weights(row['params'])}."]
    return lines


def replace_block(text: str, body: str) -> str:
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    return head + BEGIN + "\n" + body.rstrip("\n") + "\n" + END + tail


def main() -> None:
    body = ["**The learned team's training**:", "", *curve_table(), "",
            "**K = 4 on the shipped maps** (one episode per map, seed 0, budget 3 × n_free per robot):", "",
            *k4_table(), "", "**Scaling on Berlin_1_256** (46,880 coverable cells):", "", *scaling_table(), "",
            "**The tight return-to-base mission** (K = 4, battery 1.0 × n_free / K per robot, the six shipped maps "
            "below 256 × 256, the safe-return shield on):", "", *mission_table(), "",
            "**Limited communication** (K = 4, lak307d, random-32-32-20, random-64-64-20; `--comm-range 8`: "
            "maps merge only within 8 cells, Chebyshev, relays included):", "", *comm_table(), "",
            "**A 969 × 487 generated map** (independent cells, density 0.2; the same base):", "", *big_table()]
    DOC.write_text(replace_block(DOC.read_text(), "\n".join(body)))
    print("docs/teams.md team tables updated")


if __name__ == "__main__":
    main()
