"""How much a student could learn about the guide's ties from rollouts (docs/research/neural.md).

    python bench/tie_signal.py [--steps 300] [--seed 77] [--style iid|rooms|mixed] [--actor permqn/data/models/cnn-guided.pt]
        [STUDENT.pt ...]

Robots of ``configs/dqn-guided.yaml``'s training distribution (64 on generated 16-48 maps) act with
``--actor`` (greedy). At every robot whose guide offers two or more moves, each candidate's rollout
cost on the true map is computed (``permqn.learners.rollout.rollout_cost_teacher``: that move, then
the Warnsdorff-like base planner to the end; centred over the candidates), and the script prints:

* the spread of those centred costs (their mean square in tens of steps is the least-squares
  loss of a predictor that says "all moves are equal", the zero predictor);
* the centred cost of Warnsdorff's pick and of the privileged best pick (mean and its standard
  error): the per-tie signal that a tie-break can gain, against the noise a learner sees;
* how often each pick is a cheapest rollout (a uniform pick among the candidates for reference);
* for each ``STUDENT`` checkpoint (e.g. one of ``scripts/train_imitation.py --teacher
  rollout-cost``): its held-out least-squares loss (``imitation.cost_regression``) against the zero
  predictor's, how often its greedy pick is a cheapest rollout, and how often it is Warnsdorff's.

A student whose held-out loss is not below the zero predictor's has learned nothing that
generalises about the cost differences.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=77)
    p.add_argument("--style", default="iid", choices=["iid", "rooms", "mixed"], help="env.map_style of the maps")
    p.add_argument("--actor", type=Path, default=ROOT / "permqn" / "data" / "models" / "cnn-guided.pt")
    p.add_argument("students", nargs="*", type=Path)
    args = p.parse_args(argv)

    from permqn.common import checkpoint
    from permqn.learners import dqn, imitation
    from permqn.learners.rollout import base_choice, rollout_cost_teacher
    from permqn.common.config import load_config
    from permqn.envs.coverage import make_env
    from permqn.world import kernels

    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "dqn-guided.yaml",
                      ["memory.enabled=false", "dqn.eval_epsilon=0", f"seed={args.seed}", f"env.map_style={args.style}"])
    env = make_env(cfg.env, cfg.reward, seed=args.seed + 123, include_known_map=False)

    def load(path):
        q = dqn.make_qnet(cfg, env.n_channels)
        q.load_state_dict(dqn.single_network_state(checkpoint.load(path), path))
        return q.eval()

    actor = load(args.actor)
    students = {str(s): load(s) for s in args.students}
    teach = rollout_cost_teacher()
    B = env.B
    zero = base_sum = base_sq = best_sum = best_sq = 0.0
    n = base_hits = uniform_hits = 0
    st = {k: [0.0, 0, 0] for k in students}
    t0 = time.perf_counter()
    td = env.reset()
    for _ in range(args.steps):
        o = td["observation"]
        costs, tie = teach(env, td)
        if bool(tie.any()):
            c = costs[tie]
            big = torch.nan_to_num(c, nan=1e9)
            low = big.min(-1).values
            moves, _ = kernels.nearest_moves(env.world.known, env.world.visited, env.world.pos)
            base = base_choice(env.world, moves & tie[:, None])[tie]
            cb = c.gather(1, base[:, None]).squeeze(1)
            k = len(c)
            n += k
            zero += float(imitation.cost_regression(torch.zeros_like(c), c)) * k
            base_sum, base_sq = base_sum + float(cb.sum()), base_sq + float((cb ** 2).sum())
            best_sum, best_sq = best_sum + float(low.sum()), best_sq + float((low ** 2).sum())
            base_hits += int((cb <= low).sum())
            uniform_hits += float(((big == low[:, None]).sum(-1).float() / (~torch.isnan(c)).sum(-1).float()).sum())
            with torch.no_grad():
                for name, q in students.items():
                    qq = q(o[tie])
                    pick = qq.argmax(-1)
                    s = st[name]
                    s[0] += float(imitation.cost_regression(qq, c)) * k
                    s[1] += int((big.gather(1, pick[:, None]).squeeze(1) <= low).sum())
                    s[2] += int((pick == base).sum())
        with torch.no_grad():
            act = actor(o).argmax(-1)
        td = env.fast_step(act, reward=False)
        done = td["done"].reshape(B)
        if bool(done.any()):
            td = env._reset(TensorDict({"_reset": done.reshape(B, 1)}, batch_size=[B]))

    def mean_se(s, sq):
        m = s / n
        return m, math.sqrt(max(sq / n - m * m, 0.0) / n)

    print(f"# tie signal: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"configs/dqn-guided.yaml env ({B} robots, {args.style} maps), actor {args.actor}, {args.steps} steps, seed {args.seed}, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"tie states: {n}")
    print(f"zero predictor (all tied moves equal): least-squares loss {zero / n:.3f} "
          f"(RMS centred cost {10 * math.sqrt(zero / n):.1f} steps)")
    m, se = mean_se(base_sum, base_sq)
    print(f"Warnsdorff's pick: centred rollout cost {m:+.2f} +- {se:.2f} steps, a cheapest rollout in {base_hits / n:.3f}")
    m, se = mean_se(best_sum, best_sq)
    print(f"the privileged best pick: centred rollout cost {m:+.2f} +- {se:.2f} steps")
    print(f"a uniform pick among the candidates: a cheapest rollout in {uniform_hits / n:.3f}")
    for name, s in st.items():
        print(f"{name}: held-out loss {s[0] / n:.3f} (zero predictor {zero / n:.3f}), its pick a cheapest rollout "
              f"in {s[1] / n:.3f}, Warnsdorff's pick in {s[2] / n:.3f}")


if __name__ == "__main__":
    main()
