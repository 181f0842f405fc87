"""Imitation of a teacher: DAgger pretraining of the CNN Q-network.

The default *teacher* is the known-map reference's rule (:mod:`permqn.planners.reference`): the moves that start a
shortest path over the **true** map to the nearest coverable cell not yet visited. It is
privileged (it reads ``World.obstacle`` and ``World.coverable``), so it is a teacher, never a
competitor. Its answer is a *set* of moves (every first move of a shortest path), computed for the
whole batch by the one batched search, :func:`permqn.world.search.nearest_target_moves`, on a code map
built from the true map.

A classical planner can teach instead (:func:`planner_teacher`: its one move per step, read from the
robot's own known map, so nothing is privileged): the learned explorer of ``configs/dqn-guided.yaml``
starts as a copy of the Warnsdorff planner (:class:`permqn.planners.classical.WarnsdorffPolicy`) before its
DQN fine-tuning. Wrapped in the safe-return shield (``planner_teacher(name, safe_margin)``) a planner
teaches missions: the guided mission model of ``configs/dqn-mission-guided.yaml`` learns from
Warnsdorff + safe return when to turn home and when to dock (docs/missions.md), with two
additions for the few steps that decide whether a robot is stranded (``dagger``'s ``focus`` and
``monotone_spare``).

The *student* is the DQN's :class:`~permqn.learners.dqn.QNetwork` over the robot's own observation.
DAgger (Ross et al., 2011): robots act with the teacher's move with probability ``beta`` (halved
every iteration) and the student's greedy move otherwise; every visited state is stored with the
teacher's move set, and the network is fitted to the aggregate by maximising the log-probability
that its softmax gives to the teacher's set. The env runs on across iterations (episodes are reset
as they end), so late-episode states, where the pockets left behind are found again, are in the
data. The result is a ``kind: dqn`` checkpoint that ``eval.py`` loads like any other; it can also
initialise a DQN run (``dqn.init_from``, where the config has it).

Every choice here (the set likelihood, beta halving, the buffer, one pass over the buffer per
iteration) is ours.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

import torch
import torch.nn.functional as F

from permqn.common import checkpoint
from permqn.common.config import Config, to_dict
from permqn.common.errors import InputError
from permqn.world.search import nearest_target_moves
from permqn.world.cells import FREE, OBSTACLE, VISITED


def teacher_moves(world) -> torch.Tensor:
    """Bool ``[B, 4]``: the moves that start a shortest path over the true map to the nearest
    coverable, unvisited cell (all False when everything is covered). Privileged: reads the true map."""
    codes = torch.where(world.visited, VISITED, torch.where(world.coverable, FREE, OBSTACLE)).to(torch.int8)
    return nearest_target_moves(codes, world.pos)[0]


def planner_teacher(name: str, safe_margin: Optional[float] = None) -> Callable:
    """``teach(env, td) -> (moves, shielded)``: ``moves`` (bool ``[B, n_actions]``) is the move a
    classical planner (:func:`permqn.planners.make_baseline`, or ``known-map-warnsdorff``:
    :class:`permqn.planners.reference.KnownMapWarnsdorffPolicy`, privileged) takes in the step TensorDict
    ``td`` (which must hold ``"known_map"``), one-hot over the env's actions. The planner keeps its
    per-robot plans across calls and replans when the student took it off course.

    With ``safe_margin`` the planner is wrapped in the safe-return shield
    (:class:`permqn.planners.safety.SafeReturn` with that margin): the teacher of a mission model, which
    heads home when the energy left only just covers the known path home plus the margin, and docks
    there. The student learns when to turn home from what it sees (the ``home_spare`` plane); in
    evaluation no shield acts for it. ``shielded`` (bool ``[B]``) marks the robots whose move the
    shield chose, which :func:`dagger` can over-sample (``focus``); without a shield it is all false."""
    from permqn.planners import make_baseline

    policy = None
    keys = ["known_map", "position", "base", "step_count"]

    def teach(env, td):
        nonlocal policy
        if policy is None:
            if name == "known-map-warnsdorff":  # privileged: it reads the true map (a teacher only)
                from permqn.planners.reference import KnownMapWarnsdorffPolicy

                policy = KnownMapWarnsdorffPolicy(env)
            else:
                policy = make_baseline(name, env)
            if safe_margin is not None:
                from permqn.planners.safety import SafeReturn

                policy = SafeReturn(policy, env, margin=safe_margin)
                keys.extend(k for k in ("energy", "battery", "home_distance", "charging") if k in td.keys())
        out = policy(td.select(*keys).clone(False))
        moves = F.one_hot(out.get("action").reshape(env.B).long(), env.missions.n_actions).bool()
        shielded = out.get("shield").reshape(env.B) if safe_margin is not None else torch.zeros(env.B, dtype=torch.bool)
        return moves, shielded

    return teach


def window_teacher(path: Path) -> Callable:
    """``teach(env, td) -> (moves, flag)``: the move of the window scorer of a ``kind: window``
    checkpoint (:mod:`permqn.learners.window`, trained by ES on whole episodes) in the student's
    state, one-hot over the env's actions; read off the robot's known map (not privileged). Its
    heading is the robot's own (``World.heading``: the last move made, whoever chose it), so the
    teacher's tie-break is right when the student acts. ``flag`` is all false."""
    from permqn.common.checkpoint import read_checkpoint
    from permqn.learners import window

    ckpt = read_checkpoint(path)
    if ckpt["kind"] != window.KIND:
        raise InputError(path, f"a window teacher needs a kind: window checkpoint, not {ckpt['kind']!r}")
    _, make = window.policy_from_checkpoint(ckpt, Path(path))
    policy = make(None)

    def teach(env, td):
        policy.set_heading(env.world.heading.cpu().numpy())
        out = policy(td.select("known_map", "position").clone(False))
        moves = F.one_hot(out.get("action").reshape(env.B).long(), env.missions.n_actions).bool()
        return moves, torch.zeros(env.B, dtype=torch.bool)

    return teach


def set_nll(q: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
    """Mean of ``-log sum_{a in moves} softmax(q)_a`` over the rows with a non-empty teacher set."""
    logp = F.log_softmax(q, -1)
    valid = moves.any(-1)
    if not bool(valid.any()):
        return q.sum() * 0.0
    return -torch.logsumexp(logp.masked_fill(~moves, -1e9), -1)[valid].mean()


def cost_regression(q: torch.Tensor, costs: torch.Tensor, scale: float = 10.0) -> torch.Tensor:
    """Least squares of ``q`` against the negated rollout costs (``costs``: NaN where unlabelled,
    centred per row over its labelled moves) in units of ``scale`` steps, both centred over each
    row's labelled moves so that only differences between a robot's candidates are fitted; the mean
    over the rows with a label. The greedy move then has the least expected cost."""
    lab = ~torch.isnan(costs)
    rows = lab.any(-1)
    if not bool(rows.any()):
        return q.sum() * 0.0
    q, lab, y = q[rows], lab[rows], -torch.nan_to_num(costs[rows]) / scale
    k = lab.sum(-1, keepdim=True).float()
    qc = q - (q * lab).sum(-1, keepdim=True) / k
    return (((qc - y) ** 2) * lab).sum(-1).mean()


def dagger(qnet: torch.nn.Module, env, *, iterations: int, steps: int, buffer: int = 120_000,
           batch_size: int = 256, lr: float = 1e-3, beta0: float = 1.0, seed: int = 0,
           log: Optional[Callable[[str], None]] = None, teacher: Optional[Callable] = None,
           focus: float = 0.0, monotone_spare: bool = False) -> list[dict]:
    """Fit ``qnet`` to the teacher by DAgger on ``env`` (a batched :class:`~permqn.envs.coverage.CoverageEnv`).

    Args:
        qnet: the network (trained in place).
        env: the env the data comes from (its robots run on across iterations).
        iterations: DAgger iterations; iteration ``k`` acts with the teacher with probability
            ``beta0 * 0.5 ** k``.
        steps: env steps per iteration (``steps * env.B`` new samples).
        buffer: most samples kept (a ring: the oldest go first).
        batch_size: samples per gradient step; one pass over the buffer per iteration.
        lr: Adam learning rate.
        beta0: teacher probability of the first iteration (0 = the student acts from the start).
        seed: seed of the action draws and the minibatches.
        log: called with one line per iteration.
        teacher: ``teach(env, td) -> (moves, flag)``: the teacher's moves (bool ``[B, n_actions]``)
            and a bool ``[B]`` flag marking the samples ``focus`` over-samples (the safe-return
            teacher's shielded steps), as :func:`planner_teacher` returns them; ``None`` = the
            known-map reference's :func:`teacher_moves`, flagging none.
        focus: share of every minibatch drawn from the flagged samples (0 = uniform over the
            buffer). The steps home are a few percent of a mission's samples but decide whether
            the robot is stranded, so the mission model over-samples them (ours).
        monotone_spare: redraw the ``home_spare`` plane of half the minibatch's samples: a flagged
            (shielded) sample gets a value drawn uniformly at or below its own, any other one a
            value at or above it. The safe-return teacher's choice is monotone in the spare
            energy (with less it would head home all the more; with more, the planner's move
            stands), so the labels stay true; without it the student sees a low spare only where it
            erred, and learned to dither between the way home and the guide there (ours).

    Returns:
        One dict per iteration: ``beta``, ``samples``, ``loss`` (mean of the last updates),
        ``episodes`` (ended in the iteration), ``coverage`` (their mean), ``seconds``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.Adam(qnet.parameters(), lr=lr)
    data = DaggerBuffer(buffer, env.observation_spec["observation"].shape[1:])
    spare_ch = env.channel_names.index("home_spare") if monotone_spare else None
    td = env.reset()
    history = []
    t0 = time.perf_counter()
    for it in range(iterations):
        beta = beta0 * 0.5 ** it
        covered: list[float] = []
        qnet.eval()
        for _ in range(steps):
            td, ended = dagger_step(qnet, env, td, data, teacher, beta, gen)
            covered += ended
        qnet.train()
        losses = fit_student(qnet, opt, data, batch_size, focus, spare_ch, gen, td["observation"].device)
        qnet.eval()
        tail = losses[-50:] or [float("nan")]
        row = {"beta": beta, "samples": data.n, "loss": sum(tail) / len(tail), "episodes": len(covered),
               "coverage": sum(covered) / len(covered) if covered else None,
               "seconds": time.perf_counter() - t0}
        history.append(row)
        if log is not None:
            log(f"iteration {it}: beta {beta:.3f}, {data.n} samples, loss {row['loss']:.3f}, "
                f"{len(covered)} episodes ended, {row['seconds']:.0f} s")
    return history


class DaggerBuffer:
    """The aggregated DAgger data: a ring of ``size`` observations with their teacher targets (bool
    move sets, or float rollout costs for the regression form: the first samples decide) and the
    ``focus`` flags."""

    def __init__(self, size: int, obs_shape):
        self.size = int(size)
        self.obs = torch.zeros(self.size, *obs_shape, dtype=torch.uint8)
        self.tgt: Optional[torch.Tensor] = None
        self.flag = torch.zeros(self.size, dtype=torch.bool)
        self.n = self.ptr = 0  # samples held, next row to write

    def add(self, obs: torch.Tensor, targets: torch.Tensor, flagged: torch.Tensor) -> None:
        """Store ``len(obs)`` samples over the oldest ones."""
        if self.tgt is None:
            dtype = torch.float32 if targets.is_floating_point() else torch.bool
            self.tgt = torch.zeros(self.size, targets.shape[-1], dtype=dtype)
        rows = (torch.arange(len(obs)) + self.ptr) % self.size
        self.obs[rows], self.tgt[rows], self.flag[rows] = obs, targets, flagged
        self.ptr, self.n = (self.ptr + len(obs)) % self.size, min(self.size, self.n + len(obs))


def dagger_step(qnet: torch.nn.Module, env, td, data: DaggerBuffer, teacher: Optional[Callable], beta: float,
                gen: torch.Generator) -> tuple:
    """One env step of :func:`dagger`: ask the teacher, store its answer, act with the teacher's
    move (probability ``beta``) or the student's greedy one. Returns the next step's TensorDict
    (ended episodes reset) and the coverage of the episodes that ended."""
    B = env.B
    o = td["observation"]
    if teacher is None:
        teach, flagged = teacher_moves(env.world), torch.zeros(B, dtype=torch.bool)
    else:
        teach, flagged = teacher(env, td)
    teach, keep, some = student_targets(qnet, teach.to(o.device), flagged, o, env.missions.n_actions)
    data.add(o.cpu()[keep], teach.cpu()[keep], flagged.cpu()[keep])
    with torch.no_grad():
        student = qnet(o).argmax(-1)
    some = some | ~some.any(-1, keepdim=True)
    expert = torch.multinomial(some.float(), 1, generator=gen).reshape(B).to(student.device)
    act = torch.where(torch.rand(B, generator=gen).to(student.device) < beta, expert, student)
    nxt = env.fast_step(act, reward=False)
    done = nxt["done"].reshape(B)
    if not bool(done.any()):
        return nxt, []
    covered = nxt["coverage"].reshape(B)[done].tolist()
    return env.reset(nxt.set("_reset", done.reshape(B, 1))), covered


def student_targets(qnet: torch.nn.Module, teach: torch.Tensor, flagged: torch.Tensor, o: torch.Tensor,
                    n_actions: int) -> tuple:
    """``(targets, keep, expert)`` of a teacher's answer ``teach`` in the observation ``o``: the
    targets to store (a guide-restricted student's sets keep only the guide's moves), the rows to
    store (the regression form: only the labelled, ``flagged`` ones) and the moves the expert acts
    among (the cheapest rollouts, elsewhere any guide move)."""
    from permqn.learners.dqn.masks import off_guide

    home_ch = getattr(qnet, "home_guide_channel", None)
    guide_ch = getattr(qnet, "guide_mask_channel", None)
    if teach.shape[-1] < n_actions:  # a 4-move teacher in a dock env: it never docks
        teach = F.pad(teach, (0, n_actions - teach.shape[-1]))
    if teach.is_floating_point():  # only the labelled robots carry a loss: keep only them
        keep = flagged.nonzero().reshape(-1)
        best = torch.nan_to_num(teach, nan=float("inf"))
        best = (best == best.min(-1, keepdim=True).values) & ~torch.isnan(teach)
        # the expert: the cheapest rollout at a tie, elsewhere any guide move
        some = best if guide_ch is None else torch.where(
            flagged.to(o.device)[:, None], best, ~off_guide(o, guide_ch, n_actions, home_ch))
        return teach, keep, some
    if guide_ch is not None:  # a guide-restricted student learns only the teacher's guide moves
        teach = teach & ~off_guide(o, guide_ch, n_actions, home_ch)
    return teach, torch.arange(len(teach)), teach


def fit_student(qnet: torch.nn.Module, opt: torch.optim.Optimizer, data: DaggerBuffer, batch_size: int,
                focus: float, spare_ch: Optional[int], gen: torch.Generator, device) -> list[float]:
    """One pass over the aggregated data (``n // batch_size`` minibatches, ``focus`` of each drawn
    from the flagged samples): :func:`set_nll` on move sets, :func:`cost_regression` on rollout
    costs. Returns the losses."""
    n, losses = data.n, []
    focused = data.flag[:n].nonzero().reshape(-1)
    k = int(round(focus * batch_size)) if len(focused) else 0
    fit = cost_regression if data.tgt is not None and data.tgt.is_floating_point() else set_nll
    for _ in range(max(1, n // batch_size) if n else 0):
        idx = torch.randint(0, n, (batch_size - k,), generator=gen)
        if k:
            idx = torch.cat([idx, focused[torch.randint(0, len(focused), (k,), generator=gen)]])
        x = data.obs[idx]
        if spare_ch is not None:
            x = _redraw_spare(x, data.flag[idx], spare_ch, gen)
        loss = fit(qnet(x.to(device)), data.tgt[idx].to(device))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def _redraw_spare(x: torch.Tensor, flagged: torch.Tensor, channel: int, gen: torch.Generator) -> torch.Tensor:
    """``x`` (uint8 ``[n, C, L, L]``, a copy) with the constant plane ``channel`` redrawn for half the
    rows: at or below its value where ``flagged``, at or above it elsewhere (``dagger``'s
    ``monotone_spare``)."""
    v = x[:, channel, 0, 0].long()
    u = torch.rand(len(v), generator=gen)
    new = torch.where(flagged, (u * (v + 1)).floor().long(), v + (u * (256 - v)).floor().long()).clamp(0, 255)
    pick = torch.rand(len(v), generator=gen) < 0.5
    x[:, channel] = torch.where(pick, new, v).to(torch.uint8)[:, None, None]
    return x


def save_student(path: Path, cfg: Config, qnet: torch.nn.Module, env, history: list,
                 teacher: str = "known-map") -> None:
    """A ``kind: dqn`` checkpoint of the student (what eval.py loads), with the DAgger history and
    the teacher's name."""
    from permqn.learners.dqn.checkpoint import env_obs_kwargs

    checkpoint.save({
        "kind": "dqn", "version": 1, "config": to_dict(cfg), "seed": int(cfg.seed),
        "env_kwargs": env_obs_kwargs(cfg), "channel_names": list(env.channel_names),
        "in_channels": int(env.n_channels), "qnet": {k: v.cpu() for k, v in qnet.state_dict().items()},
        "memory": {}, "frames": 0, "updates": 0, "episodes": 0, "evals": 0, "final": True,
        "imitation": [{k: (float(v) if v is not None else None) for k, v in h.items()} for h in history],
        "teacher": str(teacher),
    }, Path(path))
