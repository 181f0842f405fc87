"""Exact tabular PERM-QN: Algorithm 1 with the replay of Algorithm 2 and the recall of Algorithm 3.

One Q-table over a discrete state of one fixed training map. Every environment step:

1. epsilon-greedy action from the Q-table (ties broken at random during training);
2. with the memory on, the stagnation test and, if it fires, the one-step recall of Algorithm 3
   (:func:`permqn.paper.memory.recall_actions`), which replaces the action;
3. the online update of Eq 1, :func:`q_update` with weight 1;
4. the transition goes through a :class:`permqn.paper.replay.NStepPrioritizer` (Eqs 11-12) into the
   :class:`permqn.paper.replay.PERMReplayBuffer` (Algorithm 2); every ``replay.replay_every`` steps a batch
   drawn with Eq 13 is replayed with Eq 14, :func:`q_update` with weight ``P_i``
   (``update_weight: probability``, literal) or ``P_i * len(buffer)`` (``normalized``).

Finished episodes are offered to the :class:`permqn.paper.memory.TrajectoryMemory` (Eq 16 weights). The
components switch independently: ``replay.enabled``, ``memory.enabled`` and
``reward.energy_aware`` (off = constant reward weights).

State encodings (``tabular.state``, :class:`StateEncoder`): ``position`` is the paper's cell index.
With it the greedy policy is a fixed map cell -> action, so a greedy robot that comes back to a
cell repeats what it did there and full coverage is usually impossible; the richer encodings are
ours: the visited bits of the 4 neighbours (the env's ``position_neighbours``), the number of cells
covered so far, both, and optionally battery bins. They are computed here from the step's keys.

Several robots (``tabular.robots``) can share the table (an extension for throughput). Training
runs in *rounds*: all robots start an episode together from the fixed base and the round ends when
every robot's episode has ended (a finished robot's further steps are ignored). The env is reseeded
at the start of every round from ``(seed, round)``, so a run stopped at a round boundary and resumed
from its checkpoint gives exactly the result of an uninterrupted run.

Greedy evaluation (:class:`GreedyPolicy`) takes the first maximal action (or, with
``tabular.loop_guard`` >= 0, the :func:`guarded_greedy` action, as in training) and, when the run had
the memory on, applies the same stagnation-triggered recall (documented in ``docs/research/tabular.md``).

Every default value is ours (the paper's parameter tables are not in the text we implement).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from tensordict import TensorDictBase

from permqn.common import checkpoint
from permqn.common import maps as maps_lib
from permqn.common.config import Config, from_dict, to_dict
from permqn.envs.coverage import CoverageEnv
from permqn.common.errors import InputError
from permqn.paper.memory import StagnationDetector, TrajectoryMemory, occupancy_signature, recall_actions
from permqn.evaluation.metrics import episode_metrics
from permqn.paper.replay import NStepPrioritizer, PERMReplayBuffer

#: Cheap observation settings: the tabular agent never reads ``"observation"``.
LIGHT_OBS = dict(obs_crop=3, obs_scales=(1,), obs_global=False)
STATES = ("position", "position_neighbours", "position_coverage", "position_neighbours_coverage",
          "frontier_neighbours")
#: ``frontier_neighbours`` keeps path distances 1 .. FRONTIER_DIST - 1 apart (larger ones share a value).
FRONTIER_DIST = 4
REWARD_KEYS = ("r_coverage", "r_energy", "r_path", "r_penalty", "r_terminal", "r_shaping", "reward")


# ----------------------------------------------------------------------------------------------
# Update rule
# ----------------------------------------------------------------------------------------------


def q_update(q: torch.Tensor, state, action, reward, next_state, terminal, alpha: float, gamma: float,
             weight=1.0, encoder: Optional["StateEncoder"] = None) -> torch.Tensor:
    """Eq 1 (``weight = 1``) or Eq 14 (``weight = P_i``) on a Q-table, in place, for a batch.

    ``Q(s,a) += alpha * weight * (r + gamma * max_a' Q(s',a') - Q(s,a))``; a terminal transition
    (``terminated``, not a truncation) has no successor value. All TD errors of a batch are computed
    from the table before the batch.

    Two safeguards (ours) keep the update a move *towards* the target, so it cannot diverge:
    the step ``alpha * weight`` is capped at 1 (``normalized`` weights ``P_i * size`` exceed
    ``1 / alpha`` for high-priority entries), and an ``(s, a)`` drawn several times in one batch
    gets the mean of its steps rather than their sum (prioritized sampling with replacement draws
    the top entries many times).

    Args:
        q: float table ``[n_states, 4]``, updated in place.
        state, action, next_state: long ``[N]``.
        reward: float ``[N]``.
        terminal: bool ``[N]``.
        alpha: learning rate.
        gamma: discount.
        weight: float or ``[N]`` (Eq 14's ``P_i``, or ``P_i * size`` when normalized).
        encoder: if given, ``max_a'`` runs over the actions the policy can take in ``s'`` (see
            :func:`action_values`): a masked action's entry is never updated, so letting it into
            the max would bootstrap from its initial value forever.

    Returns:
        The TD errors ``[N]``.
    """
    state, action, next_state = state.long(), action.long(), next_state.long()
    nxt = q[next_state] if encoder is None else action_values(q, next_state, encoder)
    boot = nxt.max(-1).values * (~terminal.bool()).to(q.dtype)
    td = reward.to(q.dtype) + gamma * boot - q[state, action]
    step = (alpha * torch.as_tensor(weight, dtype=q.dtype)).clamp(max=1.0).expand_as(td)
    counts = torch.zeros_like(q).index_put_((state, action), torch.ones_like(td), accumulate=True)
    q.index_put_((state, action), step * td / counts[state, action], accumulate=True)
    return td


# ----------------------------------------------------------------------------------------------
# State encodings
# ----------------------------------------------------------------------------------------------


class StateEncoder:
    """The Q-table's state index from a step's TensorDict (batched ``[B]``).

    Args:
        state: one of :data:`STATES` (see :class:`permqn.common.config.TabularConfig`).
        height, width: the training map's size.
        max_count: the largest coverage count kept apart (the training map's free cells); larger
            counts share the last value.
        battery_bins: split by battery level into this many bins (0 = off).
    """

    def __init__(self, state: str, height: int, width: int, max_count: int, battery_bins: int = 0,
                 frontier_dist: int = FRONTIER_DIST):
        if state not in STATES:
            raise ValueError(f"unknown tabular state {state!r}")
        if frontier_dist < 1:
            raise ValueError(f"frontier_dist must be >= 1, got {frontier_dist}")
        self.state, self.H, self.W = state, int(height), int(width)
        self.frontier_dist = int(frontier_dist)
        self.max_count, self.battery_bins = int(max_count), int(battery_bins)
        self.neighbours = "neighbours" in state
        self.coverage = state.endswith("coverage")
        self.frontier = state.startswith("frontier")
        n = 16 * 16 + 16 * self.frontier_dist * 16 if self.frontier else self.H * self.W * (16 if self.neighbours else 1)
        if self.coverage:
            n *= self.max_count + 1
        if self.battery_bins:
            n *= self.battery_bins
        self.n_states = n

    @property
    def env_encoding(self) -> str:
        """The env's own ``state_encoding`` this encoding builds on."""
        return "position_neighbours" if self.neighbours else "position"

    @property
    def needs_known_map(self) -> bool:
        """``frontier_neighbours`` reads ``known_map`` (its bits are known-obstacle neighbours)."""
        return self.frontier

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        s = td.get("state").reshape(-1).long()
        if self.frontier:
            known = td.get("known_map").reshape(-1, self.H, self.W)
            pos = td.get("position").reshape(-1, 2)
            _, dist, blocked, targets, first = frontier_direction(known, pos, return_first_moves=True)
            # With a target next to the robot: each neighbour's code (visited, known free, unknown,
            # blocked), because a known-free target is a sure new cell and an unknown one may be a
            # bump. Else: which moves start a shortest known path to the nearest target (all of
            # them: one tie-broken direction aliases different situations and the greedy policy
            # then loops), that path's length (clipped) and the blocked bits.
            near = (neighbour_codes(known, pos) * torch.tensor([1, 4, 16, 64])).sum(-1)
            fd = self.frontier_dist
            far = 256 + (first * fd + dist.clamp(max=fd) - 1) * 16 + blocked
            s = torch.where(targets > 0, near, far)
            self.last_distance = torch.where(first > 0, dist, torch.zeros_like(dist)).float()
        if self.coverage:
            count = td.get("n_visited").reshape(-1).clamp(max=self.max_count)
            s = s * (self.max_count + 1) + count
        if self.battery_bins:
            level = (td.get("battery").reshape(-1) * self.battery_bins).long().clamp(0, self.battery_bins - 1)
            s = s * self.battery_bins + level
        return s

    def meta(self) -> dict:
        return {"state": self.state, "height": self.H, "width": self.W, "max_count": self.max_count,
                "battery_bins": self.battery_bins, "frontier_dist": self.frontier_dist}


def frontier_direction(known: torch.Tensor, position: torch.Tensor, return_first_moves: bool = False):
    """First move of a shortest path to the nearest cell not yet visited, and that path's length
    (ours, for ``frontier_neighbours``): direction 0-3 in action order, 4 = none reachable (length 1).

    Paths run over cells not known to be obstacles (unknown cells count as passable: the robot
    cannot know better); targets are passable cells not visited. The search is the project's batched
    wavefront, :func:`permqn.world.search.nearest_target_moves` (ties: the lowest action index).

    Args:
        known: int8 ``[B, H, W]`` cell codes (:data:`permqn.envs.coverage.UNKNOWN` ... ``VISITED``).
        position: long ``[B, 2]``.

    Returns:
        ``(direction, length, blocked, targets)``, long ``[B]`` each; ``blocked`` has bit ``a`` set
        when the neighbour in direction ``a`` is a known obstacle or off the map, ``targets`` when it
        is a target itself (not visited, not a known obstacle): without these bits every direction
        with a new neighbour looks the same to the table. With ``return_first_moves`` also
        ``first``: bit ``a`` set when moving in direction ``a`` starts *a* shortest path (ties).
    """
    from permqn.world.search import nearest_target_moves, passable_and_target
    from permqn.world.cells import NEIGHBOUR_BITS, neighbours

    B, H, W = known.shape
    bits = torch.tensor(NEIGHBOUR_BITS)
    passable, target = passable_and_target(known)
    r, c, inside = neighbours(position, H, W)
    ar = torch.arange(B)[:, None]
    ok = inside & passable[ar, r, c]
    blocked = ((~ok).long() * bits).sum(-1)
    targets = ((ok & target[ar, r, c]).long() * bits).sum(-1)
    moves, dist = nearest_target_moves(known, position)
    found = moves.any(-1)
    out = torch.where(found, moves.int().argmax(-1).long(), 4)
    length = torch.where(found, dist, 1)
    first = (moves.long() * bits).sum(-1)
    if return_first_moves:
        return out, length, blocked, targets, first
    return out, length, blocked, targets


_BITS = torch.tensor([1, 2, 4, 8])


def neighbour_codes(known: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Per 4-neighbour (action order) code ``[B, 4]``: 0 visited, 1 known free and unvisited,
    2 unknown, 3 known obstacle or off the map (ours, for ``frontier_neighbours``)."""
    from permqn.world.cells import FREE, OBSTACLE, UNKNOWN

    B, H, W = known.shape
    nb = position[:, None, :] + torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]])[None]
    inside = (nb[..., 0] >= 0) & (nb[..., 0] < H) & (nb[..., 1] >= 0) & (nb[..., 1] < W)
    code = known[torch.arange(B)[:, None], nb[..., 0].clamp(0, H - 1), nb[..., 1].clamp(0, W - 1)].long()
    out = torch.zeros(B, 4, dtype=torch.long)
    out[code == FREE] = 1
    out[code == UNKNOWN] = 2
    out[(code == OBSTACLE) | ~inside] = 3
    return out


def action_values(q: torch.Tensor, s: torch.Tensor, encoder: StateEncoder) -> torch.Tensor:
    """``Q[s]``; with ``frontier_neighbours`` moves into known obstacles are masked out (ours: the
    robot knows them, and a bump is a self-loop whose value Q-learning corrects only slowly)."""
    v = q[s]
    if encoder.frontier:
        near = (s[:, None] // torch.tensor([1, 4, 16, 64])) % 4 == 3
        blocked = torch.where((s < 256)[:, None], near, (((s - 256) % 16)[:, None] & _BITS) > 0)
        v = v.masked_fill(blocked & ~blocked.all(-1, keepdim=True), -1e9)
    return v


def guarded_greedy(values: torch.Tensor, taken: torch.Tensor, margin: float) -> torch.Tensor:
    """Greedy action with the loop guard (ours, ``tabular.loop_guard``), batched ``[B]``.

    Among the allowed actions whose value is within ``margin`` of the best, take the one taken
    least often from the robot's cell so far this episode (ties: the higher value, then the lower
    index). With ``margin = 0`` only exact ties are candidates (plain greedy up to ties). Why: a
    deterministic greedy policy over an aliased state repeats itself in a cycle forever; the guard
    makes it rotate through near-equal actions instead, so the cycle is left.

    Args:
        values: ``[B, 4]`` action values (masked actions at ``-1e9``).
        taken: ``[B, 4]`` times each action was taken from the current cell this episode.
        margin: the value margin.

    Returns:
        long ``[B]`` actions.
    """
    best = values.max(-1, keepdim=True).values
    cand = (values >= best - margin) & (values > -1e8)
    cand = cand | ~cand.any(-1, keepdim=True)
    # lexicographic: fewest times taken, then highest value (values are far below 1e6 in size)
    score = -taken.to(values.dtype) * 1e6 + values.clamp(min=-1e5)
    return score.masked_fill(~cand, float("-inf")).argmax(-1)


# ----------------------------------------------------------------------------------------------
# Recall wiring (Algorithm 3 inside the tabular loop)
# ----------------------------------------------------------------------------------------------


class Recaller:
    """Stagnation test plus one-step recall for B robots, one call per environment step.

    Mirrors :class:`permqn.paper.memory.MemoryRecallModule`: the detector sees the previous step's
    transition ``state * 4 + action`` (the final action, recalled or not) and ``new_cell`` flag;
    when it reports stagnation and the memory is not empty, :func:`permqn.paper.memory.recall_actions`
    may replace the action. The Eq 15 query is the occupancy signature of the cells this episode
    has visited (:func:`permqn.paper.memory.occupancy_signature`).

    Args:
        memory: the trajectory memory.
        batch: robots B.
        window: stagnation window (``memory.window``).
        repeat_limit: allowed repeats of one transition in the window (``memory.repeat_limit``).
        match: ``first`` or ``first_viable``.
    """

    def __init__(self, memory: TrajectoryMemory, batch: int, window: int, repeat_limit: int,
                 match: str = "first"):
        self.memory = memory
        self.detector = StagnationDetector(batch, window=window, repeat_limit=repeat_limit)
        self.match = match
        self.prev_key = torch.full((batch,), -1, dtype=torch.long)

    def reset(self, mask: Optional[torch.Tensor] = None) -> None:
        self.detector.reset(mask)
        if mask is None:
            self.prev_key.fill_(-1)
        else:
            self.prev_key[mask] = -1

    def __call__(self, state, action, new_cell, free_unvisited, visited, active=None):
        """Return ``(action, fired)`` after the recall; records the final transition keys.

        Args:
            state: long ``[B]`` current states. action: long ``[B]`` the policy's actions.
            new_cell: bool ``[B]``, the step that led here entered a new cell.
            free_unvisited: bool ``[B, 4]``. visited: bool ``[B, H, W]`` this episode's cells.
            active: bool ``[B]`` robots whose episode is running (others never recall).
        """
        key = self.prev_key
        if active is not None:
            new_cell = new_cell | ~active
            key = torch.where(active, key, torch.full_like(key, -1))
        stagnating = self.detector.update(new_cell, key)
        if active is not None:
            stagnating = stagnating & active
        fired = torch.zeros_like(stagnating)
        if len(self.memory) and bool(stagnating.any()):
            rec, fired = recall_actions(self.memory, state, stagnating, free_unvisited,
                                        occupancy_signature(visited), match=self.match)
            action = torch.where(fired, rec, action)
        self.prev_key = state * 4 + action
        return action, fired


# ----------------------------------------------------------------------------------------------
# Greedy policy
# ----------------------------------------------------------------------------------------------


class GreedyPolicy:
    """The greedy tabular policy (``td -> td`` writing ``"action"``), with the recall if the
    trained run had the memory on. An episode start is recognised by ``step_count == 0``.

    Args:
        q: the Q-table ``[n_states, 4]``.
        encoder: the :class:`StateEncoder` it was trained with.
        batch: the env's B.
        memory: the trained memory, or ``None`` for no recall.
        window, repeat_limit, match: the recall settings.
    """

    def __init__(self, q, encoder: StateEncoder, batch: int, memory: Optional[TrajectoryMemory] = None,
                 window: int = 10, repeat_limit: int = 3, match: str = "first", loop_guard: float = -1.0):
        self.q, self.encoder, self.B = q, encoder, batch
        self.loop_guard = float(loop_guard)
        self.taken = torch.zeros(batch, encoder.H, encoder.W, 4, dtype=torch.long)
        self.recaller = Recaller(memory, batch, window, repeat_limit, match) if memory is not None else None
        self.visited = torch.zeros(batch, encoder.H, encoder.W, dtype=torch.bool)
        self.recalls = 0

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        s = self.encoder(td)
        values = action_values(self.q, s, self.encoder)
        if self.loop_guard >= 0:
            pos = td.get("position").reshape(-1, 2)
            start = td.get("step_count").reshape(-1) == 0
            self.taken[start] = 0
            ar = torch.arange(self.B)
            action = guarded_greedy(values, self.taken[ar, pos[:, 0], pos[:, 1]], self.loop_guard)
        else:
            action = values.argmax(-1)
        if self.recaller is not None:
            pos = td.get("position").reshape(-1, 2)
            start = td.get("step_count").reshape(-1) == 0
            if bool(start.any()):
                self.visited[start] = False
                self.recaller.reset(start)
            ar = torch.arange(self.B)
            self.visited[ar, pos[:, 0], pos[:, 1]] = True
            new_cell = td.get("new_cell").reshape(-1) | start
            action, fired = self.recaller(s, action, new_cell, td.get("free_unvisited").reshape(-1, 4),
                                          self.visited)
            self.recalls += int(fired.sum())
        if self.loop_guard >= 0:
            self.taken[ar, pos[:, 0], pos[:, 1], action] += 1
        td.set("action", action.reshape(td.batch_size))
        return td


def policy_from_checkpoint(ckpt: dict, path: Path) -> tuple[dict, Callable]:
    """``(env_kwargs, make_policy)`` of a tabular checkpoint (used by eval.py).

    The policy only applies to maps of the training map's shape; any other shape is an
    :class:`InputError` naming the checkpoint. The training map is stored in the checkpoint
    (``ckpt["map"]``, ``ckpt["start"]``) and written beside it as ``train_map.npy``.
    """
    try:
        meta = ckpt["encoder"]
        encoder = StateEncoder(meta["state"], meta["height"], meta["width"], meta["max_count"],
                               meta["battery_bins"], meta.get("frontier_dist", FRONTIER_DIST))
        q = ckpt["q"].float()
        cfg = from_dict(Config, ckpt["config"], str(path))
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise InputError(path, f"malformed tabular checkpoint ({err!r})") from None
    if tuple(q.shape) != (encoder.n_states, 4):
        raise InputError(path, f"mismatched checkpoint: Q-table {tuple(q.shape)} for {encoder.n_states} states")
    memory = None
    if cfg.memory.enabled and "memory" in ckpt:
        memory = TrajectoryMemory(cfg.memory.capacity, tuple(cfg.memory.mu), cfg.memory.retrieve_k)
        memory.load_state_dict(ckpt["memory"])

    def make_policy(env: CoverageEnv):
        if (env.H, env.W) != (encoder.H, encoder.W):
            raise InputError(path, f"mismatched checkpoint: trained on a {encoder.H}x{encoder.W} map, "
                                   f"asked to run on {env.H}x{env.W}")
        return GreedyPolicy(q, encoder, env.B, memory, cfg.memory.window, cfg.memory.repeat_limit,
                            cfg.tabular.recall_match, cfg.tabular.loop_guard)

    env_kwargs = dict(LIGHT_OBS, state_encoding=encoder.env_encoding, sensor_range=cfg.env.sensor_range)
    return env_kwargs, make_policy


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def training_map(cfg: Config) -> tuple[np.ndarray, tuple[int, int], Optional[Path]]:
    """The fixed training map, its base and its file (``None`` for a generated map)."""
    if cfg.env.map == "random":
        size = lambda v: tuple(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
        source = maps_lib.RandomMaps(size(cfg.env.random_height), size(cfg.env.random_width),
                                     size(cfg.env.obstacle_density))
        grid = source.sample(1, torch.Generator().manual_seed(cfg.seed))[0].numpy().astype(bool)
        path = None
    else:
        path = Path(cfg.env.map)
        grid = np.asarray(maps_lib.load_map(path, cfg.env.cell_size), dtype=bool)
    if cfg.env.start is not None:
        start = (int(cfg.env.start[0]), int(cfg.env.start[1]))
    else:
        start = maps_lib.pick_start(grid, np.random.default_rng(cfg.seed))
    maps_lib.validate_map(grid, str(path or "random map"), start)
    maps_lib.check_memory(*grid.shape, cfg.tabular.robots, cfg.env.memory_limit_gb, str(path or "env.random_height"))
    return grid, start, path


def _env_kwargs(cfg: Config, encoder: StateEncoder, start) -> dict:
    e = cfg.env
    return dict(LIGHT_OBS, start=start, energy_budget=e.energy_budget, sensor_range=e.sensor_range,
                return_to_base=e.return_to_base, budget_factor=e.budget_factor, max_steps=e.max_steps,
                reward=cfg.reward, high_cost_density=e.high_cost_density, high_cost=e.high_cost,
                dynamic_obstacles=e.dynamic_obstacles, state_encoding=encoder.env_encoding,
                include_known_map=encoder.needs_known_map, memory_limit_gb=e.memory_limit_gb)


def epsilon_at(cfg: Config, round_index: int) -> float:
    """Epsilon of a round: ``max(end, start * decay**round)``."""
    t = cfg.tabular
    return max(t.epsilon_end, t.epsilon_start * t.epsilon_decay ** round_index)


@dataclasses.dataclass
class _Round:
    """The state of one training round of :class:`TabularTrainer` (one episode per robot)."""

    td: TensorDictBase  # the current step
    s: torch.Tensor  # the robots' encoded states
    dist: Optional[torch.Tensor]  # frontier distances (distance shaping)
    active: torch.Tensor  # robots still in their episode
    visited: torch.Tensor  # [B, H, W] cells visited in the episode
    taken: torch.Tensor  # [B, H, W, 4] moves taken per cell (the loop guard)
    recaller: Optional["Recaller"]
    prios: Optional[list]  # one NStepPrioritizer per robot (replay on)
    sums: torch.Tensor  # reward parts summed per robot
    recalls: torch.Tensor
    final: list  # per robot: (last step, last state, last position) once its episode ended
    length: torch.Tensor  # episode lengths
    new_cell: torch.Tensor
    step: int = 0
    hist_s: list = dataclasses.field(default_factory=list)
    hist_p: list = dataclasses.field(default_factory=list)
    hist_a: list = dataclasses.field(default_factory=list)


class TabularTrainer:
    """The training state of one run (Q-table, buffer, memory, generator, counters, history).

    Args:
        cfg: the run's config.
    """

    def __init__(self, cfg: Config):
        if cfg.tabular.robots < 1:
            raise InputError("tabular.robots", f"must be at least 1, got {cfg.tabular.robots}")
        if cfg.tabular.battery_bins < 0:
            raise InputError("tabular.battery_bins", f"must be >= 0, got {cfg.tabular.battery_bins}")
        self.cfg = cfg
        self.grid, self.start, self.map_path = training_map(cfg)
        H, W = self.grid.shape
        n_cells = int((~self.grid).sum())
        t = cfg.tabular
        self.encoder = StateEncoder(t.state, H, W, n_cells, t.battery_bins, t.frontier_dist)
        self.q = torch.full((self.encoder.n_states, 4), float(t.q_init))
        self.gen = torch.Generator().manual_seed(cfg.seed)
        rp = cfg.replay
        self.buffer = PERMReplayBuffer(rp.capacity, self.gen, epsilon=rp.epsilon) if rp.enabled else None
        m = cfg.memory
        self.memory = TrajectoryMemory(m.capacity, tuple(m.mu), m.retrieve_k, replace=m.replace) if m.enabled else None
        self.B = t.robots
        self.env = CoverageEnv(self.grid, batch_size=[self.B], seed=cfg.seed,
                               **_env_kwargs(cfg, self.encoder, self.start))
        self.round = 0
        self.env_steps = 0
        self.wall = 0.0
        self.first_99: Optional[int] = None
        self.history: dict = {"episode_coverage": [], "eval": []}

    # -- persistence ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        out = {
            "kind": "tabular",
            "config": to_dict(self.cfg),
            "encoder": self.encoder.meta(),
            "q": self.q.clone(),
            "map": torch.as_tensor(self.grid),
            "start": list(self.start),
            "round": self.round,
            "episodes": self.round * self.B,
            "env_steps": self.env_steps,
            "wall_s": self.wall,
            "first_99": -1 if self.first_99 is None else self.first_99,
            "history": self.history,
            "rng": self.gen.get_state(),
        }
        if self.buffer is not None:
            out["buffer"] = self.buffer.state_dict()
        if self.memory is not None:
            out["memory"] = self.memory.state_dict()
        return out

    def load_state_dict(self, ckpt: dict, path: Path) -> None:
        if ckpt.get("kind") != "tabular":
            raise InputError(path, "not a tabular checkpoint")
        if tuple(ckpt["q"].shape) != tuple(self.q.shape) or not torch.equal(ckpt["map"], torch.as_tensor(self.grid)):
            raise InputError(path, "mismatched checkpoint: its map or state encoding differs from the config's")
        self.q = ckpt["q"].clone()
        self.round = int(ckpt["round"])
        self.env_steps = int(ckpt["env_steps"])
        self.wall = float(ckpt["wall_s"])
        self.first_99 = None if int(ckpt["first_99"]) < 0 else int(ckpt["first_99"])
        self.history = ckpt["history"]
        self.gen.set_state(ckpt["rng"])
        if self.buffer is not None:
            self.buffer.load_state_dict(ckpt["buffer"])
        if self.memory is not None:
            self.memory.load_state_dict(ckpt["memory"])

    # -- one round -----------------------------------------------------------------------------

    def run_round(self) -> list[dict]:
        """One episode per robot (see the module docstring); returns the episodes' stats."""
        self.env.set_seed(self.cfg.seed * 1_000_003 + self.round)
        eps = epsilon_at(self.cfg, self.round)
        rnd = self._start_round(self.env.reset())
        while True:
            a = self._act(rnd, eps)
            rnd.td.set("action", a)
            nxt = self.env.step(rnd.td).get("next")
            self.env_steps += 1
            rnd.step += 1
            s2 = self._learn_step(rnd, a, nxt)
            if not bool(rnd.active.any()):
                break
            rnd.new_cell = nxt.get("new_cell").reshape(self.B)
            rnd.td, rnd.s = nxt, s2
        stats = self._end_round(rnd)
        self.round += 1
        return stats

    def _start_round(self, td: TensorDictBase) -> "_Round":
        """The state of a round whose episodes start with the reset step ``td``."""
        B, enc, rp = self.B, self.encoder, self.cfg.replay
        visited = torch.zeros(B, enc.H, enc.W, dtype=torch.bool)
        pos = td.get("position")
        visited[torch.arange(B), pos[:, 0], pos[:, 1]] = True
        recaller = None
        if self.memory is not None:
            m = self.cfg.memory
            recaller = Recaller(self.memory, B, m.window, m.repeat_limit, self.cfg.tabular.recall_match)
        prios = [NStepPrioritizer(rp.n_step, rp.gamma, rp.time_decay, rp.epsilon) for _ in range(B)] \
            if self.buffer is not None else None
        s = enc(td)
        return _Round(td=td, s=s, dist=enc.last_distance if enc.frontier else None,
                      active=torch.ones(B, dtype=torch.bool), visited=visited,
                      taken=torch.zeros(B, enc.H, enc.W, 4, dtype=torch.long), recaller=recaller, prios=prios,
                      sums=torch.zeros(B, len(REWARD_KEYS)), recalls=torch.zeros(B, dtype=torch.long),
                      final=[None] * B, length=torch.zeros(B, dtype=torch.long),
                      new_cell=torch.ones(B, dtype=torch.bool))

    def _act(self, rnd: "_Round", eps: float) -> torch.Tensor:
        """The robots' actions: epsilon-greedy on the Q-table (loop guard, recalls of the memory)."""
        B, t, gen, td = self.B, self.cfg.tabular, self.gen, rnd.td
        ar = torch.arange(B)
        values = action_values(self.q, rnd.s, self.encoder)
        noisy = values + 1e-6 * torch.rand(B, 4, generator=gen)
        if t.loop_guard >= 0:
            cur = td.get("position")
            greedy = guarded_greedy(noisy, rnd.taken[ar, cur[:, 0], cur[:, 1]], t.loop_guard)
        else:
            greedy = noisy.argmax(-1)
        explore = torch.rand(B, generator=gen) < eps
        # random action among the allowed ones (all four unless masked)
        rand = (torch.rand(B, 4, generator=gen) + (values > -1e8).float()).argmax(-1)
        a = torch.where(explore, rand, greedy)
        if rnd.recaller is not None:
            a, fired = rnd.recaller(rnd.s, a, rnd.new_cell, td.get("free_unvisited"), rnd.visited, rnd.active)
            rnd.recalls += fired.long()
        if t.loop_guard >= 0:
            cur = td.get("position")
            rnd.taken[ar, cur[:, 0], cur[:, 1], a] += 1
        rnd.hist_s.append(rnd.s)
        rnd.hist_p.append(td.get("position"))
        rnd.hist_a.append(a)
        return a

    def _learn_step(self, rnd: "_Round", a: torch.Tensor, nxt: TensorDictBase) -> torch.Tensor:
        """Learn from the step ``nxt`` of the robots still in their episode (Q update, shaping,
        replay) and close the episodes that end; returns the next states."""
        B, t, rp, enc, q = self.B, self.cfg.tabular, self.cfg.replay, self.encoder, self.q
        s = rnd.s
        r = nxt.get("reward").reshape(B)
        term = nxt.get("terminated").reshape(B)
        done = nxt.get("done").reshape(B)
        s2 = enc(nxt)
        if t.distance_shaping and enc.frontier:
            # potential-based shaping (ours, see TabularConfig.distance_shaping); Phi = 0 at the end
            d2 = torch.where(term, torch.zeros_like(enc.last_distance), enc.last_distance)
            r = r + t.distance_shaping * (rnd.dist - t.gamma * d2)
            rnd.dist = enc.last_distance
        idx = rnd.active.nonzero().reshape(-1)
        q_update(q, s[idx], a[idx], r[idx], s2[idx], term[idx], t.alpha, t.gamma, encoder=enc)
        rnd.sums[idx] += torch.stack([nxt.get(k).reshape(B) for k in REWARD_KEYS], -1)[idx]
        pos = nxt.get("position")
        # only robots still in their episode: a finished one keeps stepping with the batch, and
        # its later cells must not enter its Eq 15 signature or the logged image
        rnd.visited[idx, pos[idx, 0], pos[idx, 1]] = True
        if rnd.prios is not None:
            self._push(rnd.prios, idx, s, a, r, s2, term, done, nxt)
            if rnd.step % rp.replay_every == 0 and len(self.buffer) >= rp.batch_size:
                _, probs, batch = self.buffer.sample(rp.batch_size, self.gen)
                w = probs if rp.update_weight == "probability" else probs * len(self.buffer)
                q_update(q, batch["state"], batch["action"], batch["reward"], batch["next_state"],
                         batch["done"], t.alpha, t.gamma, w, encoder=enc)
        for b in (done & rnd.active).nonzero().reshape(-1).tolist():
            rnd.final[b] = (nxt[b].clone(), s2[b].item(), pos[b].clone())
            rnd.length[b] = rnd.step
        rnd.active = rnd.active & ~done
        return s2

    def _end_round(self, rnd: "_Round") -> list[dict]:
        """The stats of the round's episodes; with the memory on, each trajectory goes to it."""
        stats = []
        S, P, A = torch.stack(rnd.hist_s, 1), torch.stack(rnd.hist_p, 1), torch.stack(rnd.hist_a, 1)
        for b in range(self.B):
            last, s_last, p_last = rnd.final[b]
            m = episode_metrics(last, self.env.return_to_base)
            n = int(rnd.length[b])
            m.update({k: float(rnd.sums[b, i]) for i, k in enumerate(REWARD_KEYS)})
            m["recalls"] = int(rnd.recalls[b])
            m["visited"] = rnd.visited[b].clone()
            stats.append(m)
            if self.memory is not None:
                states = torch.cat([S[b, :n], torch.tensor([s_last])])
                positions = torch.cat([P[b, :n], p_last[None]])
                actions = torch.cat([A[b, :n], torch.tensor([-1])])
                efficiency = m["coverage"] / max(m["energy_used"], 1e-9)
                self.memory.add(states, positions, actions, m["success"], efficiency,
                                m["path_length"], occupancy_signature(rnd.visited[b]))
        return stats

    def _push(self, prios, idx, s, a, r, s2, term, done, nxt) -> None:
        """Feed the active robots' transitions to their prioritizers; add released ones in one batch."""
        cols = torch.stack([s, a, s2, nxt.get("n_visited").reshape(-1), nxt.get("path_length").reshape(-1),
                            nxt.get("step_count").reshape(-1)], -1)[idx].tolist()
        rl, tl, dl = r[idx].tolist(), term[idx].tolist(), done[idx].tolist()
        out = []
        for j, b in enumerate(idx.tolist()):
            sb, ab, s2b, expl, pl, sc = cols[j]
            out += prios[b].push(sb, ab, rl[j], s2b, tl[j], expl, pl, sc)
            if dl[j] and not tl[j]:
                out += prios[b].flush()  # truncated: no more rewards will come
        if out:
            self.buffer.add(torch.tensor([o["state"] for o in out]), torch.tensor([o["action"] for o in out]),
                            torch.tensor([o["reward"] for o in out]), torch.tensor([o["next_state"] for o in out]),
                            torch.tensor([o["done"] for o in out]), torch.tensor([o["priority"] for o in out]))

    # -- evaluation ----------------------------------------------------------------------------

    def greedy_coverage(self) -> dict:
        """A quick greedy episode on the training map from the base (stops when stuck)."""
        cfg = self.cfg
        env = CoverageEnv(self.grid, batch_size=[1], seed=cfg.seed, **_env_kwargs(cfg, self.encoder, self.start))
        saved = self.memory.recalls if self.memory is not None else 0
        policy = GreedyPolicy(self.q, self.encoder, 1, self.memory, cfg.memory.window,
                              cfg.memory.repeat_limit, cfg.tabular.recall_match, cfg.tabular.loop_guard)
        stuck_limit = cfg.tabular.eval_stuck or int((~self.grid).sum())
        td = env.reset()
        since_new = 0
        while True:
            nxt = env.step(policy(td)).get("next")
            since_new = 0 if bool(nxt.get("new_cell").reshape(-1)[0]) else since_new + 1
            if bool(nxt.get("done").reshape(-1)[0]) or since_new >= stuck_limit:
                break
            td = nxt
        if self.memory is not None:
            self.memory.recalls = saved
        m = episode_metrics(nxt[0], env.return_to_base)
        m["recalls"] = policy.recalls
        return m

    def final_evaluation(self, run_dir: Path) -> dict:
        """``metrics.json``: :func:`permqn.evaluation.episodes.evaluate_maps` on the training map."""
        from permqn.evaluation.episodes import evaluate_maps

        cfg = self.cfg
        map_path = self.map_path
        if map_path is None:
            map_path = run_dir / "train_map.npy"
        np.save(run_dir / "train_map.npy", self.grid)
        saved = self.memory.recalls if self.memory is not None else 0
        e = cfg.env
        extra = dict(LIGHT_OBS, state_encoding=self.encoder.env_encoding, sensor_range=e.sensor_range,
                     energy_budget=e.energy_budget, max_steps=e.max_steps,
                     high_cost_density=e.high_cost_density, high_cost=e.high_cost,
                     dynamic_obstacles=e.dynamic_obstacles)

        def make_policy(env):
            return GreedyPolicy(self.q, self.encoder, env.B, self.memory, cfg.memory.window,
                                cfg.memory.repeat_limit, cfg.tabular.recall_match, cfg.tabular.loop_guard)

        result, _ = evaluate_maps(make_policy, [map_path], episodes=cfg.train.eval_episodes, seed=cfg.seed,
                                  start=self.start, budget_factor=e.budget_factor,
                                  return_to_base=e.return_to_base, reward=cfg.reward, env_kwargs=extra,
                                  cell_size=e.cell_size if self.map_path is not None else None,
                                  memory_limit_gb=e.memory_limit_gb)
        if self.memory is not None:
            self.memory.recalls = saved
        return result


def _log_episode(logger, m: dict, episode: int, eps: float, trainer: TabularTrainer) -> None:
    values = {
        "train/coverage": m["coverage"], "train/steps": m["steps"], "train/steps_ratio": m["steps_ratio"],
        "train/path_length": m["path_length"], "train/bumps": m["bumps"], "train/revisits": m["revisits"],
        "train/returned": m["returned"], "train/success": m["success"], "train/epsilon": eps,
        "train/recalls": m["recalls"],
        "train/buffer_size": len(trainer.buffer) if trainer.buffer is not None else 0,
        "train/memory_size": len(trainer.memory) if trainer.memory is not None else 0,
    }
    for k in REWARD_KEYS:
        values[f"train/{k}"] = m[k]
    logger.scalars(values, episode)


def train(cfg: Config, run_dir: Path, logger, resume: bool = False) -> dict:
    """Train tabular PERM-QN; write ``checkpoint.pt`` and ``metrics.json`` in ``run_dir``.

    Args:
        cfg: the run's config (``mode: tabular``).
        run_dir: the run directory (exists).
        logger: a :class:`permqn.common.logging.RunLogger`.
        resume: continue from ``run_dir/checkpoint.pt``.

    Returns:
        The ``metrics.json`` dict: the greedy evaluation on the training map (eval.py's JSON
        shape) plus ``policy``, ``seed`` and a ``training`` summary.
    """
    from permqn.common.checkpoint import read_checkpoint
    from permqn.evaluation.plotting import coverage_image

    # The tabular loop is thousands of tiny tensor ops: intra-op threads only add contention
    # (measured: 6 ms instead of 0.09 ms for one Q-table lookup on a loaded 2-core machine).
    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    trainer = TabularTrainer(cfg)
    ckpt_path = run_dir / "checkpoint.pt"
    if resume:
        trainer.load_state_dict(read_checkpoint(ckpt_path), ckpt_path)
    B = trainer.B
    total_rounds = math.ceil(cfg.train.episodes / B)
    stop_rounds = math.ceil(cfg.train.stop_at / B) if cfg.train.stop_at > 0 else total_rounds
    stop_rounds = min(stop_rounds, total_rounds)
    every = lambda n: max(1, math.ceil(n / B)) if n > 0 else 0  # noqa: E731  episodes -> rounds
    eval_r, ckpt_r, img_r = every(cfg.train.eval_every), every(cfg.train.checkpoint_every), every(cfg.logging.image_every)
    bar = None
    if cfg.logging.progress:
        from tqdm import tqdm

        bar = tqdm(total=total_rounds * B, initial=trainer.round * B, unit="ep", desc="tabular", leave=False)
    while trainer.round < stop_rounds:
        t0 = time.perf_counter()
        eps = epsilon_at(cfg, trainer.round)
        stats = trainer.run_round()
        trainer.wall += time.perf_counter() - t0
        r = trainer.round  # rounds done
        for b, m in enumerate(stats):
            episode = (r - 1) * B + b
            _log_episode(logger, m, episode, eps, trainer)
            trainer.history["episode_coverage"].append(m["coverage"])
        logger.scalars({"time/env_steps": trainer.env_steps, "time/steps_per_s": trainer.env_steps * B / max(trainer.wall, 1e-9)}, r * B)
        if img_r and r % img_r == 0:
            logger.image("images/coverage", coverage_image(trainer.grid, stats[0]["visited"].numpy()), r * B)
        if eval_r and (r % eval_r == 0 or r == stop_rounds):
            g = trainer.greedy_coverage()
            trainer.history["eval"].append([r * B, g["coverage"], g["steps"]])
            logger.scalars({"eval/coverage": g["coverage"], "eval/steps": g["steps"], "eval/recalls": g["recalls"]}, r * B)
            if trainer.first_99 is None and g["coverage"] >= 0.99:
                trainer.first_99 = r * B
        if bar is not None:
            bar.update(B)
            bar.set_postfix(cov=f"{sum(m['coverage'] for m in stats) / B:.3f}", eps=f"{eps:.3f}")
        if ckpt_r and r % ckpt_r == 0:
            checkpoint.save(trainer.state_dict(), ckpt_path)
    if bar is not None:
        bar.close()
    checkpoint.save(trainer.state_dict(), ckpt_path)
    result = trainer.final_evaluation(run_dir)
    agg = result["aggregate"]
    logger.scalars({f"eval/final_{k}": agg[k] for k in ("coverage", "steps_ratio", "t99", "success", "returned")},
                   trainer.round * B)
    metrics = {"policy": str(ckpt_path), "seed": cfg.seed, **result, "training": {
        "episodes": trainer.round * B, "rounds": trainer.round, "robots": B, "env_steps": trainer.env_steps,
        "wall_s": trainer.wall, "first_99_episode": trainer.first_99,
        "recalls": trainer.memory.recalls if trainer.memory is not None else 0,
        "buffer_size": len(trainer.buffer) if trainer.buffer is not None else 0,
        "memory_size": len(trainer.memory) if trainer.memory is not None else 0,
        "start": list(trainer.start), "train_map": str(trainer.map_path or run_dir / "train_map.npy"),
        "eval_history": trainer.history["eval"], "episode_coverage": trainer.history["episode_coverage"],
    }}
    checkpoint.write_json(run_dir / "metrics.json", metrics)
    return metrics
