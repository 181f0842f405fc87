"""A learned explorer trained on whole episodes: a window scorer fitted by evolution strategies.

Why this model. The guide-restricted CNN of ``configs/dqn-guided.yaml`` learns whatever its
teacher does and no more (docs/research/neural.md, "Guide actions"): per-decision labels from rollouts are
too noisy to teach a tie-break, and Q-learning's one-step targets cannot see a choice's effect on
backtracking a hundred steps later. What decides an episode's length is the *sum* of those
choices, so this model is fitted to that sum directly: the objective is the mean steps_ratio of
whole episodes on generated maps, and the optimiser is evolution strategies (Salimans et al.,
2017), which needs only episode lengths. For ES to be cheap enough on two cores the policy is
small and the simulator compiled: a generation of the shipped recipe (12 antithetic pairs, 64
generated maps of 24-96 cells a side) takes about 7.5 s.

The policy (ours). Every step, each adjacent cell still to cover (unknown, or known free and not
visited) is a candidate; the robot takes the candidate with the highest score. The score is linear
in an **egocentric window** of the robot's known map around the candidate cell: the
``(2R + 1) x (2R + 1)`` cells around it, in the frame of the move (forward = the move's direction),
mirrored left-right (a cell and its mirror image share a weight, so the model is symmetric), each
cell one of four classes (blocked: a known obstacle or off the map; unknown; visited; known free
and not visited), one weight per cell and class (blocked is the reference, 0), plus one weight for
keeping the heading. When no adjacent cell is open the robot takes a first move of a shortest
known path to the nearest such cell, choosing among those moves with a second block of weights of
the same form (``far``; without it, the first in action order). Nothing of the true map is read.

Warnsdorff's rule (:class:`permqn.planners.classical.WarnsdorffPolicy`: the candidate with the fewest open
neighbours, then the heading) is one point of this family (:func:`warnsdorff_weights`), and ES
starts there: the learned model can only improve on the best planner by finding what it misses
(for example the cells two steps away that a move would cut off, or the risk of bumping into an
unknown cell).

The policy and the simulator share one compiled decision (:func:`_choose`), so what ES optimises
is what ``eval.py`` runs. The simulator follows the env's rules (the same as
:mod:`permqn.learners.rollout`'s): a move into an obstacle or off the map bumps and marks a known
obstacle, the forward sensor marks up to ``sensor_range`` cells ahead and stops at the first
obstacle, every action costs one unit of energy, an episode ends when the coverable cells are
visited or the energy is spent (a cell left costs 2 steps in the objective).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.errors import InputError
from permqn.learners import es
from permqn.world import kernels
from permqn.world.cells import FREE, NEIGHBOUR_OFFSETS, OBSTACLE, UNKNOWN, VISITED

KIND = "window"
MOVES_NP = np.asarray(NEIGHBOUR_OFFSETS, dtype=np.int64)
#: classes of a window cell; BLOCKED is the reference class (weight 0)
BLOCKED, OPEN_UNKNOWN, SEEN_VISITED, OPEN_FREE = 0, 1, 2, 3


def block_size(radius: int) -> int:
    """Weights of one block: ``(2R + 1)`` rows x ``(R + 1)`` mirrored columns x 3 classes, + heading."""
    return (2 * radius + 1) * (radius + 1) * 3 + 1


def n_weights(radius: int, far: bool) -> int:
    """Length of the weight vector: one block, or two with ``far`` (the far moves' own block)."""
    return block_size(radius) * (2 if far else 1)


def weight_index(radius: int, forward: int, side: int, cls: int) -> int:
    """Index in a block of the weight of window cell ``(forward, side)`` (offsets from the candidate
    cell in the move's frame, ``|side|`` used: mirrored) and class ``cls`` (1, 2 or 3)."""
    if not (1 <= cls <= 3):
        raise ValueError(f"class must be 1, 2 or 3 (blocked is the reference), got {cls}")
    return ((forward + radius) * (radius + 1) + abs(side)) * 3 + cls - 1


def warnsdorff_weights(radius: int = 2, far: bool = False) -> torch.Tensor:
    """The weights that make the scorer Warnsdorff's rule: -2 for each open 4-neighbour of the
    candidate (the cell ahead and the two beside it; the cell behind is the robot's own, visited),
    +1 for keeping the heading, so the score orders the candidates as
    :class:`permqn.planners.classical.WarnsdorffPolicy`'s key ``(open neighbours, not the heading)`` does,
    and ties go to action order. The far block (if any) is 0: the first move in action order."""
    w = torch.zeros(n_weights(radius, far), dtype=torch.float64)
    for forward, side in ((1, 0), (0, 1)):  # (0, 1) is both sides: mirrored
        for cls in (OPEN_UNKNOWN, OPEN_FREE):
            w[weight_index(radius, forward, side, cls)] = -2.0
    w[block_size(radius) - 1] = 1.0
    return w


def window_classes(known: torch.Tensor, visited: torch.Tensor, cell: tuple[int, int], move: int,
                   radius: int) -> torch.Tensor:
    """Reference (plain torch) of what the compiled scorer reads: the class of every window cell
    ``[2R + 1 (forward), 2R + 1 (side, -R..R)]`` around ``cell`` in the frame of ``move``
    (``known`` int8 codes UNKNOWN/FREE/OBSTACLE ``[H, W]``, ``visited`` bool ``[H, W]``)."""
    H, W = known.shape
    fr, fc = NEIGHBOUR_OFFSETS[move]
    lr, lc = -fc, fr
    out = torch.zeros(2 * radius + 1, 2 * radius + 1, dtype=torch.long)
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            r, c = cell[0] + i * fr + j * lr, cell[1] + i * fc + j * lc
            if not (0 <= r < H and 0 <= c < W) or int(known[r, c]) == OBSTACLE:
                cls = BLOCKED
            elif bool(visited[r, c]):
                cls = SEEN_VISITED
            elif int(known[r, c]) == UNKNOWN:
                cls = OPEN_UNKNOWN
            else:
                cls = OPEN_FREE
            out[i + radius, j + radius] = cls
    return out


def window_score(classes: torch.Tensor, weights: torch.Tensor, radius: int) -> float:
    """Reference of the score of one window (:func:`window_classes`) under one block of weights
    (the heading term excluded)."""
    s = 0.0
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            cls = int(classes[i + radius, j + radius])
            if cls != BLOCKED:
                s += float(weights[weight_index(radius, i, j, cls)])
    return s


if kernels.numba is not None:
    nearest_one = kernels.nearest_one
    njit = kernels.njit

    @njit()
    def _scratch(HW):
        """The search's scratch arrays (:func:`permqn.world.kernels.bfs_scratch`), a search id and the
        first-move mask."""
        stamp, bits, layer, nxt, in_next = kernels.bfs_scratch(HW)
        return stamp, bits, layer, nxt, in_next, np.zeros(1, dtype=np.int64), np.empty(4, dtype=np.bool_)

    @njit()
    def cell_class(known, visited, r, c, H, W):
        if r < 0 or r >= H or c < 0 or c >= W or known[r, c] == OBSTACLE:
            return 0
        if visited[r, c]:
            return 2
        if known[r, c] == UNKNOWN:
            return 1
        return 3

    @njit()
    def score_at(known, visited, nr, nc, fr, fc, H, W, w, off, R):
        lr, lc = -fc, fr
        s = 0.0
        for i in range(-R, R + 1):
            for j in range(-R, R + 1):
                cl = cell_class(known, visited, nr + i * fr + j * lr, nc + i * fc + j * lc, H, W)
                if cl > 0:
                    s += w[off + ((i + R) * (R + 1) + abs(j)) * 3 + cl - 1]
        return s

    @njit()
    def _choose(known, visited, r, c, heading, w, R, moves, sc):
        """The policy's move from ``(r, c)`` (-1: nothing reachable left to cover)."""
        H, W = known.shape
        nb = (2 * R + 1) * (R + 1) * 3 + 1
        a, best = -1, -1e300
        for q in range(4):
            rr, cc = r + moves[q, 0], c + moves[q, 1]
            cl = cell_class(known, visited, rr, cc, H, W)
            if cl == 1 or cl == 3:
                s = score_at(known, visited, rr, cc, moves[q, 0], moves[q, 1], H, W, w, 0, R)
                if q == heading:
                    s += w[nb - 1]
                if s > best:
                    a, best = q, s
        if a >= 0:
            return a
        stamp, bits, layer, nxt, in_next, sid, mv = sc
        sid[0] += 1
        nearest_one(known, visited, r, c, sid[0], stamp, bits, layer, nxt, in_next, mv)
        for q in range(4):
            if mv[q]:
                if w.shape[0] == nb:  # no far block: the first in action order
                    return q
                s = score_at(known, visited, r + moves[q, 0], c + moves[q, 1], moves[q, 0], moves[q, 1], H, W, w, nb, R)
                if q == heading:
                    s += w[2 * nb - 1]
                if s > best:
                    a, best = q, s
        return a

    @njit()
    def _choose_batch(known, visited, pos, heading, w, R, moves, out):
        """``out[b]``: the move of robot ``b`` (``known`` int8 UNKNOWN/FREE/OBSTACLE and ``visited``
        bool ``[B, H, W]``)."""
        B, H, W = known.shape
        sc = _scratch(H * W)
        for b in range(B):
            out[b] = _choose(known[b], visited[b], pos[b, 0], pos[b, 1], heading[b], w, R, moves, sc)

    @njit()
    def _episode(obstacle, known, visited, r, c, heading, remaining, energy, sensor_range, moves, w, R):
        """Steps (plus 2 per cell left) the policy ``w`` needs from one robot's state (its true
        ``obstacle`` map, ``known`` / ``visited``, modified in place, ``remaining`` cells to cover)."""
        H, W = obstacle.shape
        sc = _scratch(H * W)
        steps = 0
        while remaining > 0 and steps < energy:
            a = _choose(known, visited, r, c, heading, w, R, moves, sc)
            if a < 0:
                break
            steps += 1
            heading = a
            r, c, gained = kernels.simulate_move(obstacle, known, visited, r, c, a, sensor_range, moves)
            remaining -= gained
        return steps + 2 * remaining

    @njit(parallel=True)
    def _episodes(obstacle, known0, visited0, pos0, heading0, remaining0, energy0, sensor_range, moves, w, R, out):
        """``out[b]``: :func:`_episode` of robot ``b`` from its state (``pos0``, ``heading0``,
        ``remaining0`` cells to cover, ``energy0`` steps of energy; the arrays are not modified)."""
        for b in kernels.numba.prange(obstacle.shape[0]):
            out[b] = _episode(obstacle[b], known0[b].copy(), visited0[b].copy(), pos0[b, 0], pos0[b, 1], heading0[b],
                              remaining0[b], energy0[b], sensor_range, moves, w, R)


def _need_numba() -> None:
    if kernels.numba is None:
        raise RuntimeError("the window scorer is compiled by numba, which is not installed")


def check_weights(weights: torch.Tensor, radius: int) -> np.ndarray:
    w = np.ascontiguousarray(torch.as_tensor(weights, dtype=torch.float64).numpy())
    if w.ndim != 1 or w.shape[0] not in (block_size(radius), 2 * block_size(radius)):
        raise ValueError(f"weights of length {w.shape} do not fit radius {radius} "
                         f"(expected {block_size(radius)} or {2 * block_size(radius)})")
    return w


class WorldState:
    """A frozen copy of a CPU :class:`permqn.world.core.World`'s state after a reset: what the
    simulator starts every policy of an ES generation from (the same maps and bases for all)."""

    def __init__(self, world):
        self.obstacle = world.obstacle.numpy().copy()
        self.known = world.known.numpy().copy()
        self.visited = world.visited.numpy().copy()
        self.pos = world.pos.numpy().astype(np.int64).copy()
        self.heading = world.heading.numpy().astype(np.int64).copy()
        self.remaining = (world.n_free - world.n_visited).numpy().astype(np.int64).copy()
        self.energy = torch.floor(world.energy).long().numpy().copy()
        self.n_free = world.n_free.numpy().astype(np.float64).copy()
        self.sensor_range = int(world.sensor_range)


def simulate(state: WorldState, weights: torch.Tensor, radius: int) -> np.ndarray:
    """Steps_ratio (steps / n_free, a cell left costing 2 steps) of every robot of ``state`` run to
    the end with the window policy ``weights`` (float64 ``[B]``; numba threads split the robots)."""
    _need_numba()
    w = check_weights(weights, radius)
    out = np.empty(state.obstacle.shape[0], dtype=np.int64)
    _episodes(state.obstacle, state.known, state.visited, state.pos, state.heading, state.remaining, state.energy,
              state.sensor_range, MOVES_NP, w, int(radius), out)
    return out / state.n_free


class WindowPolicy(TensorDictModuleBase):
    """The greedy window policy in an env (reads ``"known_map"`` and ``"position"``; keeps each
    robot's heading, the last move, reset to up at a new episode as the world's). The heading is the
    policy's own last move, as the planning baselines keep theirs: under a wrapper that replaces
    moves (``SafeReturn``) it can differ from the world's until the next reset; a caller that moves
    the robots itself sets it with :meth:`set_heading`.

    Args:
        weights: the weight vector (:func:`n_weights` long).
        radius: the window radius R.
    """

    reads_observation = False  # permqn.evaluation.episodes: the env need not render the network observation

    def __init__(self, weights: torch.Tensor, radius: int):
        super().__init__()
        _need_numba()
        self.in_keys = ["known_map", "position", "step_count"]
        self.out_keys = ["action"]
        self.radius = int(radius)
        self._w = check_weights(weights, self.radius)
        self._heading = np.zeros(0, dtype=np.int64)

    def set_heading(self, heading: np.ndarray) -> None:
        """Set every robot's heading (the last move made): for a caller whose robots were moved by
        someone else, as the DAgger teacher's are when the student acts."""
        self._heading = np.ascontiguousarray(heading, dtype=np.int64).copy()

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if "known_map" not in td.keys():
            raise KeyError("the window policy reads 'known_map': build the env with include_known_map=True")
        known = td.get("known_map")
        H, W = known.shape[-2:]
        codes = np.ascontiguousarray(known.reshape(-1, H, W).to("cpu", torch.int8).numpy())
        pos = np.ascontiguousarray(td.get("position").reshape(-1, 2).to("cpu", torch.int64).numpy())
        B = codes.shape[0]
        if self._heading.shape[0] != B:
            self._heading = np.zeros(B, dtype=np.int64)
        if "step_count" in td.keys():
            self._heading[td.get("step_count").reshape(-1).cpu().numpy() == 0] = 0
        visited = codes == VISITED
        known = np.where(visited, np.int8(FREE), codes)
        out = np.empty(B, dtype=np.int64)
        _choose_batch(known, visited, pos, self._heading, self._w, self.radius, MOVES_NP, out)
        stay = out < 0
        if stay.any():  # nothing reachable left to cover: bump into a blocked side (no move)
            from permqn.planners.classical import stay_action

            for b in np.flatnonzero(stay):
                out[b] = stay_action(codes[b].tobytes(), H, W, int(pos[b, 0]) * W + int(pos[b, 1]))
        self._heading[:] = out
        device = td.get("position").device
        td.set("action", torch.as_tensor(out, device=device).reshape(td.batch_size))
        return td


def evolve(draw: Callable[[int], WorldState], weights: torch.Tensor, radius: int, *, generations: int,
           population: int, sigma: float, lr: float, seed: int, holdout: Optional[WorldState] = None,
           eval_every: int = 10, log: Optional[Callable[[int, dict, torch.Tensor], None]] = None
           ) -> tuple[torch.Tensor, list]:
    """Evolution strategies (:func:`permqn.learners.es.evolve`: antithetic pairs, common maps per
    generation, Adam; ours: the settings of ``scripts/train_window.py``) minimising the mean
    steps_ratio of the window policy on the maps ``draw(generation)`` returns; ``holdout`` (fixed
    maps, never trained on) is scored every ``eval_every`` generations. Returns the final weights
    and the history (``generation``, ``train``, ``holdout``, ``seconds`` per logged generation);
    ``log`` is called with each and the weights of that generation."""
    w0 = check_weights(weights, radius)
    fitness = lambda state, w: float(simulate(state, torch.from_numpy(w), radius).mean())  # noqa: E731
    on_log = None if log is None else (lambda g, row, w: log(g, row, torch.from_numpy(w)))
    w, history = es.evolve(draw, w0, fitness, generations=generations, population=population, sigma=sigma, lr=lr,
                           seed=seed, holdout=holdout, eval_every=eval_every, log=on_log)
    return torch.from_numpy(w), history


def to_checkpoint(weights: torch.Tensor, radius: int, train: dict, history: list) -> dict:
    """A ``kind: window`` checkpoint (plain tensors and numbers: loads with ``weights_only=True``)."""
    far = int(weights.shape[0]) == 2 * block_size(radius)
    return {"kind": KIND, "radius": int(radius), "far": far, "weights": weights.to(torch.float64).clone(),
            "train": dict(train), "history": list(history)}


def policy_from_checkpoint(ckpt: dict, path: Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` for a ``kind: window`` checkpoint (used by ``eval.py``): the
    policy reads only the known map, so the env renders a minimal observation."""
    try:
        radius = int(ckpt["radius"])
        weights = torch.as_tensor(ckpt["weights"], dtype=torch.float64)
        check_weights(weights, radius)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"window checkpoint is malformed ({e})") from None
    if kernels.numba is None:
        raise InputError(path, "a window checkpoint runs on compiled kernels: install numba (pip install numba)")
    env_kwargs = dict(obs_crop=3, obs_scales=(1,), obs_global=False)
    return env_kwargs, lambda env: WindowPolicy(weights, radius)
