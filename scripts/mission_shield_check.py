"""How often a mission model leaves its way home where the safe-return teacher would head home.

    python scripts/mission_shield_check.py checkpoints/cnn-mission-guided.pt --random 64 0.2 32 --seed 60001

Every checkpoint runs ``recharge`` episodes (budget 0.5 x n_free per charge, at most 20 charges)
on generated maps (``RandomMaps``, the env seeded ``--seed``: no shipped map), batched, with no
shield. At every step the teacher it was trained on (Warnsdorff + :class:`permqn.safety.SafeReturn`
at ``--margin``, :func:`permqn.agents.imitation.planner_teacher`) is asked what it would do; where
it would head home (a *shield state*, the robot away from the base), the model's move counts as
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

from permqn.agents import checkpoint_policy  # noqa: E402
from permqn.agents.imitation import planner_teacher  # noqa: E402
from permqn.envs import CoverageEnv  # noqa: E402
from permqn.errors import cli_errors  # noqa: E402
from permqn.maps import RandomMaps  # noqa: E402


def shield_check(path: Path, size: int, density: float, episodes: int, seed: int, margin: float,
                 charges: int = 20) -> dict:
    """Stranded episodes, shield states and off-home moves of checkpoint ``path`` (see the module)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env_kwargs, make = checkpoint_policy(path)
    env_kwargs = dict(env_kwargs, dock=True, recharge=charges, charge_steps=1, include_known_map=True)
    env = CoverageEnv(RandomMaps(size, size, density), batch_size=[episodes], budget_factor=0.5,
                      return_to_base=True, seed=seed, **env_kwargs)
    policy, teach = make(env), planner_teacher("warnsdorff", margin)
    B = env.B
    td = env.reset()
    done_before = torch.zeros(B, dtype=torch.bool)
    shield_states = off_home = stranded = 0
    coverage = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(int(env._max_steps.max()) + 1):
            action = policy(td).get("action").reshape(B).long()
            _, shielded = teach(env, td)
            home = env.home.moves()
            on_way = action == 4  # the dock
            moving = (action < 4).nonzero().reshape(-1)
            on_way[moving] = home[moving, action[moving]]
            asked = ~done_before & shielded.cpu() & (td["home_distance"].reshape(B) > 0)
            shield_states += int(asked.sum())
            off_home += int((asked & ~on_way).sum())
            td = env.fast_step(action, observation=True, reward=False)
            done = td["done"].reshape(B)
            ended = done & ~done_before
            stranded += int((ended & td["stranded"].reshape(B)).sum())
            coverage += td["coverage"].reshape(B)[ended].tolist()
            done_before |= done
            if bool(done_before.all()):
                break
    return {"checkpoint": str(path), "maps": f"{size}x{size}, density {density}", "episodes": B, "seed": seed,
            "stranded": stranded, "coverage": sum(coverage) / max(len(coverage), 1),
            "shield_states": shield_states, "off_home": off_home, "off_home_rate": off_home / max(shield_states, 1)}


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
