"""Are a DQN checkpoint's Q-values near the returns its policy gets? (value under/over-estimation)

    python bench/dqn_value_check.py CHECKPOINT [CHECKPOINT ...] [--robots 16] [--steps 700] [--window 400]

For each checkpoint: greedy rollouts with 5% random moves (seeded) of ``--robots`` robots on maps of
the checkpoint's own training distribution (``env`` group of its config, env seed 777, not a
training seed), ``--steps`` steps; prints the mean of ``max_a Q(s, a)`` and of the realized
discounted return ``G_t = r_t + gamma (1 - terminated_t) G_{t+1}`` (the checkpoint's ``dqn.gamma``)
over the first ``--window`` steps (the tail's missing rewards weigh ``gamma**(steps - window)``).
A network near its fixed point has the two close; far below means the value is still propagating.
The network alone: no memory module, no loop breaker.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402


def value_vs_return(path: str, robots: int = 16, steps: int = 700, window: int = 400, eps: float = 0.05) -> dict:
    """``{"frames", "mean_max_q", "mean_return"}`` of one checkpoint (see the module docstring)."""
    from permqn.common.checkpoint import read_checkpoint
    from permqn.learners import dqn
    from permqn.common.config import Config, from_dict
    from permqn.envs.coverage import make_env

    ck = read_checkpoint(Path(path))
    cfg = from_dict(Config, ck["config"], str(path))
    env = make_env(cfg.env, cfg.reward, seed=777, batch_size=robots)
    qnet = dqn.qnet_from_checkpoint(cfg, ck, path, env.n_channels, env.channel_names)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    qs, rewards, terms = [], [], []
    with torch.no_grad():
        for _ in range(steps):
            q = qnet(td["observation"])
            rnd = torch.rand(env.B, generator=gen) < eps
            td["action"] = torch.where(rnd, torch.randint(0, 4, (env.B,), generator=gen), q.argmax(-1))
            qs.append(q.max(-1).values)
            out, td = env.step_and_maybe_reset(td)
            rewards.append(out["next", "reward"].reshape(-1))
            terms.append(out["next", "terminated"].reshape(-1).float())
    g, returns = torch.zeros(env.B), []
    for t in reversed(range(steps)):
        g = rewards[t] + cfg.dqn.gamma * (1 - terms[t]) * g
        returns.append(g)
    returns = torch.stack(returns[::-1])
    return {"frames": int(ck.get("frames", 0)), "mean_max_q": float(torch.stack(qs)[:window].mean()),
            "mean_return": float(returns[:window].mean())}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=700)
    p.add_argument("--window", type=int, default=400)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print("| checkpoint | frames | mean max Q | mean realized return |\n| --- | ---: | ---: | ---: |")
    for c in args.checkpoints:
        r = value_vs_return(c, args.robots, args.steps, args.window)
        print(f"| {c} | {r['frames']:,} | {r['mean_max_q']:.2f} | {r['mean_return']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
