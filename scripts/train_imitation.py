"""Pretrain the CNN by imitation of the known-map reference (DAgger; permqn.learners.imitation).

    python scripts/train_imitation.py [--config dqn|FILE.yaml] [--iterations 10] [--steps 600]
        [--init CHECKPOINT] [--teacher known-map|known-map-warnsdorff|frontier|warnsdorff|boustrophedon|rollout|rollout-cost|window]
        [--teacher-checkpoint WINDOW.pt]
        [--safe-return MARGIN [--focus SHARE] [--monotone-spare]] [--out runs/models/cnn-imitation.pt] [group.key=value ...]

The env, observation and network come from the config (a DQN config); the trajectory memory and
the loop breaker are switched off in the written checkpoint, so ``permqn-eval --policy OUT`` runs the
network alone. ``--init`` continues from a checkpoint's weights (then the student acts from the
start: beta 0); it and ``--teacher-checkpoint`` take a shipped model's name or a path. Model
selection must not use the maps a results table reports (the env draws generated maps). ``--out``
is never a shipped model (``permqn/data/models``): the run ends by printing how to copy the result
there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from permqn.common import names  # noqa: E402
from permqn.common.errors import InputError, cli_errors  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="dqn", help="a shipped config's name or a YAML file (default: dqn)")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--steps", type=int, default=600, help="env steps per iteration (all robots at once)")
    p.add_argument("--buffer", type=int, default=120_000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--init", help="start from this checkpoint's weights (beta 0): a shipped model's name or a path")
    p.add_argument("--teacher", default="known-map", choices=["known-map", "known-map-warnsdorff", "frontier", "warnsdorff",
                                                          "boustrophedon", "rollout", "rollout-cost", "window"],
                   help="known-map: the privileged reference's moves; known-map-warnsdorff: the privileged tour "
                        "with Warnsdorff's tie-break; rollout: at a tie of the guide's moves, those whose "
                        "simulated completion on the true map is shortest (permqn.learners.rollout, privileged); "
                        "rollout-cost: the same rollouts' costs, fitted by least squares (the student learns the "
                        "expected cost of each tied move); window: the ES-trained window scorer of "
                        "--teacher-checkpoint (permqn.learners.window); else a classical planner's move")
    p.add_argument("--teacher-checkpoint", help="with --teacher window: its kind: window checkpoint "
                                                 "(a shipped model's name, e.g. window-es, or a path)")
    p.add_argument("--rollout-samples", type=int, default=0,
                   help="with --teacher rollout: simulate on this many sampled completions of the unknown cells "
                        "(not privileged) instead of the true map (0)")
    p.add_argument("--rollout-margin", type=float, default=-1,
                   help="with --teacher rollout: keep the base planner's pick at a tie unless a rollout beats it "
                        "by more than this many steps (-1: always the shortest rollouts)")
    p.add_argument("--safe-return", type=float, default=None, metavar="MARGIN",
                   help="wrap the planner teacher in the safe-return shield with this margin (a mission "
                        "teacher: it heads home and docks; the config needs the dock, e.g. env.return_to_base)")
    p.add_argument("--focus", type=float, default=0.0,
                   help="share of each minibatch drawn from the shield's steps (with --safe-return; ours: 0.25)")
    p.add_argument("--monotone-spare", action="store_true",
                   help="with --safe-return: redraw the home_spare plane of half of each minibatch, lower for the "
                        "shield's steps and higher for the others (the teacher's choice is monotone in it)")
    p.add_argument("--out", type=Path, default=ROOT / names.RETRAIN_DIR / "cnn-imitation.pt",
                   help="the checkpoint written at the end (default runs/models/cnn-imitation.pt)")
    p.add_argument("overrides", nargs="*")
    args = p.parse_args(argv)
    args.config = names.config_path(args.config)
    if args.init is not None:
        args.init = names.model_path(args.init, "--init")
    teacher_given = args.teacher_checkpoint  # as named on the command line, for the checkpoint's record
    if args.teacher_checkpoint is not None:
        args.teacher_checkpoint = names.model_path(args.teacher_checkpoint, "--teacher-checkpoint")
    names.check_not_shipped(args.out)
    for name in ("iterations", "steps", "buffer"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}", f"must be >= 1, got {getattr(args, name)}")
    if not args.lr > 0:
        raise InputError("--lr", f"must be > 0, got {args.lr}")
    if not 0 <= args.focus < 1:
        raise InputError("--focus", f"must be in [0, 1), got {args.focus}")
    if args.focus and args.safe_return is None:
        raise InputError("--focus", "needs --safe-return (it over-samples the shield's steps)")
    if args.monotone_spare and args.safe_return is None:
        raise InputError("--monotone-spare", "needs --safe-return (it redraws the spare energy of the shield's steps)")
    if (args.teacher == "window") != (args.teacher_checkpoint is not None):
        raise InputError("--teacher-checkpoint", "is needed with --teacher window, and only there")
    if args.safe_return is not None:
        if args.teacher in ("known-map", "rollout", "rollout-cost", "window"):
            raise InputError("--safe-return", "needs a planner teacher (--teacher warnsdorff, ...)")
        if not args.safe_return >= 0:
            raise InputError("--safe-return", f"must be >= 0, got {args.safe_return}")
    import torch

    from permqn.common import checkpoint
    from permqn.learners import dqn, imitation
    from permqn.common.config import load_config
    from permqn.envs.coverage import make_env

    cfg = load_config(args.config, list(args.overrides) + ["memory.enabled=false", "dqn.eval_epsilon=0"])
    if args.monotone_spare and not cfg.env.obs_home_guide:
        raise InputError(args.config, "--monotone-spare needs env.obs_home_guide: true (the home_spare plane)")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.dqn.threads)
    planner = args.teacher not in ("known-map", "rollout", "rollout-cost")
    env = make_env(cfg.env, cfg.reward, seed=cfg.seed + 123, include_known_map=planner)
    qnet = dqn.make_qnet(cfg, env.n_channels)
    if args.init is not None:
        qnet.load_state_dict(dqn.single_network_state(checkpoint.load(args.init), args.init))
    if args.teacher == "rollout":
        from permqn.learners.rollout import rollout_teacher

        teacher = rollout_teacher(margin=args.rollout_margin, samples=args.rollout_samples, seed=cfg.seed)
    elif args.teacher == "rollout-cost":
        from permqn.learners.rollout import rollout_cost_teacher

        teacher = rollout_cost_teacher(samples=args.rollout_samples, seed=cfg.seed)
    elif args.teacher == "window":
        teacher = imitation.window_teacher(args.teacher_checkpoint)
    else:
        teacher = imitation.planner_teacher(args.teacher, args.safe_return) if planner else None
    history = imitation.dagger(qnet, env, iterations=args.iterations, steps=args.steps, buffer=args.buffer,
                               lr=args.lr, focus=args.focus, monotone_spare=args.monotone_spare, beta0=0.0 if args.init is not None else 1.0, seed=cfg.seed,
                               log=lambda line: print(line, file=sys.stderr, flush=True),
                               teacher=teacher)
    name = args.teacher if args.safe_return is None else f"{args.teacher} + safe return (margin {args.safe_return:g})"
    if args.teacher == "window":
        name = str(teacher_given)  # the ES-trained window scorer (permqn.learners.window)
    imitation.save_student(args.out, cfg, qnet, env, history, teacher=name)
    print(f"wrote {args.out}\n{names.trained_model_note(args.out)}")


if __name__ == "__main__":
    with cli_errors():
        main()
