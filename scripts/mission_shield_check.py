"""How often a mission model leaves its way home where the safe-return teacher would head home.

    python scripts/mission_shield_check.py permqn/data/models/cnn-mission-guided.pt --random 64 0.2 32 --seed 60001

Every checkpoint runs ``recharge`` episodes (budget 0.5 x n_free per charge, at most 20 charges)
on generated maps (``RandomMaps``, the env seeded ``--seed``: no shipped map), batched, with no
shield, by eval.py's episode loop (:func:`permqn.evaluation.episodes.run_episodes`). At every step the
teacher it was trained on (Warnsdorff + :class:`permqn.planners.safety.SafeReturn` at ``--margin``,
:func:`permqn.learners.imitation.planner_teacher`) is asked what it would do; where it would head
home (a *shield state*: the robot away from the base, its episode not over), the model's move counts as
*off home* unless it is a move of a shortest known path home or the dock. Stranding is rare (a few
episodes in a hundred); off-home moves at shield states are its precursor, frequent enough to
compare models on a few thousand shield states. Prints one JSON line per checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.learners import checkpoint_policy  # noqa: E402
from permqn.learners.imitation import planner_teacher  # noqa: E402
from permqn.envs.coverage import CoverageEnv  # noqa: E402
from permqn.evaluation.episodes import run_episodes  # noqa: E402
from permqn.common.errors import cli_errors  # noqa: E402
from permqn.common.maps import RandomMaps  # noqa: E402


def shield_check(path: Path, size: int, density: float, episodes: int, seed: int, margin: float,
                 charges: int = 20) -> dict:
    """Stranded episodes, shield states and off-home moves of checkpoint ``path`` (see the module)."""
    env_kwargs, make = checkpoint_policy(path)
    env_kwargs = dict(env_kwargs, dock=True, recharge=charges, charge_steps=1, include_known_map=True)
    env = CoverageEnv(RandomMaps(size, size, density), batch_size=[episodes], budget_factor=0.5,
                      return_to_base=True, seed=seed, **env_kwargs)
    policy, teach = make(env), planner_teacher("warnsdorff", margin)
    count = {"shield_states": 0, "off_home": 0}
    ended = torch.zeros(env.B, dtype=torch.bool)  # episodes over (the loop steps on until all are)

    def track(env) -> None:
        end = env.world.outcome()
        ended.logical_or_((end.terminated | end.truncated).cpu())

    def counted(td):
        """The model's action, and the teacher's verdict on it (episodes not over, away from the base)."""
        td = policy(td)
        action = td.get("action").reshape(env.B).long()
        _, shielded = teach(env, td)
        home = env.home.moves()
        on_way = action == 4  # the dock
        moving = (action < 4).nonzero().reshape(-1)
        on_way[moving] = home[moving, action[moving]]
        asked = ~ended & shielded.cpu() & (td["home_distance"].reshape(env.B) > 0).cpu()
        count["shield_states"] += int(asked.sum())
        count["off_home"] += int((asked & ~on_way).sum())
        return td

    eps, _ = run_episodes(env, counted, on_step=track)
    n = count["shield_states"]
    return {"checkpoint": str(path), "maps": f"{size}x{size}, density {density}", "episodes": env.B, "seed": seed,
            "stranded": int(sum(e["stranded"] for e in eps)), "coverage": sum(e["coverage"] for e in eps) / len(eps),
            "shield_states": n, "off_home": count["off_home"], "off_home_rate": count["off_home"] / max(n, 1)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--random", nargs=3, type=float, default=[64, 0.2, 32], metavar=("SIZE", "DENSITY", "EPISODES"),
                   help="generated maps: side, obstacle density, episodes (default 64 0.2 32)")
    p.add_argument("--seed", type=int, default=60001)
    p.add_argument("--margin", type=float, default=4.0, help="the teacher's safe-return margin (as trained)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    size, density, episodes = int(args.random[0]), float(args.random[1]), int(args.random[2])
    with cli_errors():
        for path in args.checkpoints:
            print(json.dumps(shield_check(path, size, density, episodes, args.seed, args.margin)), flush=True)


if __name__ == "__main__":
    main()
