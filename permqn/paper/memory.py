"""Trajectory memory and memory-guided recall (paper: "Memory network utilization", Eqs 15-16,
Algorithm 3; docs/spec.md#memory).

The memory keeps the trajectories of finished episodes, each weighted by Eq 16. When the robot
stagnates (no new cell for a while, or a transition repeated too often) the trajectories whose
*signature* is nearest to the current one by Eq 15 are retrieved; if the robot's current state
occurs exactly in one of them and the stored move out of it leads to a cell that is known free and
not yet visited, that one action is taken instead of the Q-policy's. The Q-policy resumes on the
next step.

Pieces:

- :func:`path_weight` (Eq 16) and :func:`euclidean_distance` (Eq 15): pure functions.
- :func:`occupancy_signature`: the signature vector we compare with Eq 15 (see below).
- :class:`TrajectoryMemory`: capacity-bounded store, weight-based replacement, k-nearest retrieval.
- :class:`StagnationDetector`: batched stagnation test.
- :func:`recall_actions`: Algorithm 3, batched over environments.
- :class:`MemoryRecallModule`: the same as a ``tensordict`` module that follows a Q-policy inside a
  :class:`~tensordict.nn.TensorDictSequential` (the neural mode), switchable with ``enabled``.

**Signature (our choice).** Eq 15 compares "the agent's current state vector" with stored ones, and
the paper uses it to find trajectories "whose spatial distribution is broadly similar". A tabular
state (a cell index) is a single integer, so Eq 15 over it would only measure how far apart two cell
numbers are. We therefore compare the *visited-cell occupancy pooled to a small fixed grid*
(:func:`occupancy_signature`, default 8 x 8 = 64 numbers, each the fraction of visited cells in one
block of the map): for a stored trajectory, the cells it visited; for the query, the cells the
current episode has visited so far. It has a fixed size whatever the map size, it describes exactly
the spatial distribution of a path, and the query can be computed online from what the robot knows.
The start position alone was rejected: every episode from the same base would be at distance 0.
:class:`TrajectoryMemory` accepts any fixed-length float vector, so other signatures can be used.

Every default value in this module is ours: the paper's parameter tables are not in the text we
implement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from permqn.common.errors import InputError
from permqn.world import kernels

Number = Union[int, float]
TensorOrNumber = Union[torch.Tensor, int, float]

NUM_ACTIONS = 4  # 0 = up, 1 = down, 2 = left, 3 = right (the paper's order)

__all__ = [
    "MemoryRecallModule",
    "StagnationDetector",
    "Trajectory",
    "TrajectoryMemory",
    "euclidean_distance",
    "occupancy_signature",
    "path_weight",
    "recall_actions",
]


# ----------------------------------------------------------------------------------------------
# Equations
# ----------------------------------------------------------------------------------------------


def path_weight(
    success_rate: TensorOrNumber,
    energy_efficiency: TensorOrNumber,
    path_length: TensorOrNumber,
    mu1: TensorOrNumber,
    mu2: TensorOrNumber,
    mu3: TensorOrNumber,
) -> TensorOrNumber:
    """Path weight of a trajectory, Eq 16: ``mu1*R_success + mu2*E_efficiency + mu3/PathLength``.

    The paper requires ``mu1 + mu2 + mu3 = 1``; a sum off by more than 1e-6 is an error. A path
    length of 0 (an episode that never moved) is treated as 1 so the compactness term stays finite.

    Args:
        success_rate: ``R_success``, the trajectory's success (1/0 for one episode, or a rate).
        energy_efficiency: ``E_efficiency``; we pass coverage gained per unit of energy spent.
        path_length: ``PathLength`` of the trajectory (cells moved).
        mu1: weight of the success term.
        mu2: weight of the efficiency term.
        mu3: weight of the compactness term ``1/PathLength``.

    Returns:
        The weight, a float if every argument is a number, else a tensor (broadcast).

    Raises:
        ValueError: if ``mu1 + mu2 + mu3`` differs from 1 by more than 1e-6.
    """
    total = mu1 + mu2 + mu3
    off = torch.as_tensor(total, dtype=torch.float64) - 1.0
    if bool((off.abs() > 1e-6).any()):
        raise ValueError(f"path_weight: mu1 + mu2 + mu3 must sum to 1, got {_fmt(total)}")
    if isinstance(path_length, torch.Tensor):
        path_length = torch.where(path_length == 0, torch.ones_like(path_length), path_length)
    elif path_length == 0:
        path_length = 1.0
    return mu1 * success_rate + mu2 * energy_efficiency + mu3 / path_length


def euclidean_distance(a, b) -> TensorOrNumber:
    """Euclidean distance between state vectors, Eq 15: ``sqrt(sum_i (a_i - b_i)**2)``.

    The sum runs over the last dimension; leading dimensions broadcast, so
    ``euclidean_distance(q[:, None, :], m[None, :, :])`` is the ``[Q, M]`` distance matrix.

    Args:
        a: ``s_current``, a tensor ``[..., n]``, a sequence of numbers or a number.
        b: ``s_memory``, the same kind, broadcastable against ``a``.

    Returns:
        A tensor ``[...]`` when either input is a tensor; otherwise a float (for two vectors or
        two numbers) or a tensor (for nested sequences).
    """
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        a_t = torch.as_tensor(a)
        b_t = torch.as_tensor(b)
        if not a_t.is_floating_point():
            a_t = a_t.double() if not b_t.is_floating_point() else a_t.to(b_t.dtype)
        if not b_t.is_floating_point():
            b_t = b_t.to(a_t.dtype)
        return torch.sqrt(((a_t - b_t) ** 2).sum(-1))
    a_t = torch.as_tensor(a, dtype=torch.float64)
    b_t = torch.as_tensor(b, dtype=torch.float64)
    if a_t.ndim == 0 and b_t.ndim == 0:
        return float(abs(a_t - b_t))
    out = torch.sqrt(((a_t - b_t) ** 2).sum(-1))
    return float(out) if out.ndim == 0 else out


def occupancy_signature(mask: torch.Tensor, grid: int = 8) -> torch.Tensor:
    """The signature we compare with Eq 15: a boolean map pooled to a fixed ``grid x grid``.

    Each output number is the fraction of True cells in one block of the map (adaptive average
    pooling, so blocks are as even as the map size allows). Used on the visited-cell mask: a stored
    trajectory's visited cells at the end of its episode, and the current episode's visited cells
    at query time. The default grid (8, 64 numbers) is ours.

    Args:
        mask: bool or float ``[..., H, W]``.
        grid: side of the pooled grid.

    Returns:
        Float ``[..., grid * grid]``.
    """
    if mask.ndim < 2:
        raise ValueError(
            f"occupancy_signature: expected a [..., H, W] mask, got shape {tuple(mask.shape)}"
        )
    lead = mask.shape[:-2]
    x = mask.reshape(-1, 1, *mask.shape[-2:]).float()
    pooled = F.adaptive_avg_pool2d(x, grid)
    return pooled.reshape(*lead, grid * grid)


def _fmt(x) -> str:
    if isinstance(x, torch.Tensor):
        return str(x.tolist())
    return repr(x)


# ----------------------------------------------------------------------------------------------
# Memory
# ----------------------------------------------------------------------------------------------


@dataclass
class Trajectory:
    """One stored trajectory, as returned by :meth:`TrajectoryMemory.retrieve`.

    Args:
        states: long ``[T]``, the state ``s_j`` before action ``j``.
        positions: long ``[T, 2]``, the robot's (row, col) at ``s_j``.
        actions: long ``[T]``, the action ``a_j`` taken in ``s_j`` (-1 = none, never recalled).
        success: the success value it was stored with.
        energy_efficiency: the energy efficiency it was stored with.
        path_length: the path length it was stored with.
        weight: its Eq 16 path weight.
        signature: float ``[D]``, its Eq 15 vector.
        distance: Eq 15 distance to the query (``nan`` outside a retrieval).
    """

    states: torch.Tensor
    positions: torch.Tensor
    actions: torch.Tensor
    success: float
    energy_efficiency: float
    path_length: float
    weight: float
    signature: torch.Tensor
    distance: float = math.nan


#: Full-capacity rules of :class:`TrajectoryMemory` (``lowest`` is docs/spec.md#memory's default).
REPLACE_RULES = ("lowest", "lighter")


class TrajectoryMemory:
    """The paper's memory network M: finished episodes' trajectories weighted by Eq 16.

    When the memory is full a new trajectory replaces the lowest-weight stored one (docs/spec.md#memory,
    ``replace="lowest"``, the default). ``replace="lighter"`` (ours) replaces it only if the new one
    weighs strictly more, as Algorithm 2 does for the replay buffer, and drops it otherwise: a
    memory that keeps its heaviest trajectories instead of its latest.
    Retrieval returns the ``retrieve_k`` trajectories whose signature is nearest to the query by
    Eq 15 (ties: the older slot first).

    Args:
        capacity: M, the number of trajectories kept (ours: a small number such as 20 keeps
            retrieval cheap).
        mu: ``(mu1, mu2, mu3)`` of Eq 16, summing to 1. Default (0.5, 0.3, 0.2) is ours: success
            first, then efficiency; ``1/PathLength`` is small for real paths, so mu3 mostly breaks
            ties between short episodes.
        retrieve_k: how many nearest trajectories one retrieval returns (ours: 3, as in the paper's
            Fig. 4, which shows three retrieved trajectories).
        replace: the full-capacity rule, ``lowest`` (docs/spec.md#memory: the lowest-weight trajectory is
            replaced) or ``lighter`` (only when the new one weighs more).
        device: where the stored tensors live.

    Attributes:
        recalls: number of recalled actions that fired (counted by :func:`recall_actions`).
    """

    def __init__(
        self,
        capacity: int = 20,
        mu: Sequence[float] = (0.5, 0.3, 0.2),
        retrieve_k: int = 3,
        device: Union[str, torch.device, None] = None,
        replace: str = "lowest",
    ):
        if replace not in REPLACE_RULES:
            raise InputError("TrajectoryMemory", f"replace must be one of {REPLACE_RULES}, got {replace!r}")
        self.replace = replace
        if int(capacity) < 1:
            raise InputError("TrajectoryMemory", f"capacity must be >= 1, got {capacity}")
        if int(retrieve_k) < 1:
            raise InputError("TrajectoryMemory", f"retrieve_k must be >= 1, got {retrieve_k}")
        mu = tuple(float(m) for m in mu)
        if len(mu) != 3:
            raise ValueError(f"TrajectoryMemory: mu must be (mu1, mu2, mu3), got {mu}")
        path_weight(0.0, 0.0, 1.0, *mu)  # validates the sum
        self.capacity = int(capacity)
        self.mu = mu
        self.retrieve_k = int(retrieve_k)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.recalls = 0
        self._clear()

    def _clear(self) -> None:
        self._states: list[torch.Tensor] = []
        self._positions: list[torch.Tensor] = []
        self._actions: list[torch.Tensor] = []
        self._signatures = torch.zeros(0, 0, device=self.device)
        # columns: success, energy efficiency, path length, Eq 16 weight
        self._stats = torch.zeros(0, 4, dtype=torch.float64, device=self.device)
        self._padded = None  # cache for recall: (device, states, actions, candidate) [n, L]

    def __len__(self) -> int:
        return len(self._states)

    @property
    def weights(self) -> torch.Tensor:
        """Eq 16 weights of the stored trajectories, float64 ``[len(self)]``, in slot order."""
        return self._stats[:, 3].clone()

    @property
    def signatures(self) -> torch.Tensor:
        """Stored signatures, float ``[len(self), D]``, in slot order."""
        return self._signatures

    def add(
        self,
        states: torch.Tensor,
        positions: torch.Tensor,
        actions: torch.Tensor,
        success: float,
        energy_efficiency: float,
        path_length: float,
        signature: torch.Tensor,
    ) -> bool:
        """Offer a finished episode's trajectory to the memory.

        Args:
            states: long ``[T]``: ``s_j``, the (tabular, or any integer) state before action ``j``.
            positions: long ``[T, 2]``: the robot's (row, col) at ``s_j``.
            actions: long ``[T]``: ``a_j`` taken in ``s_j``; -1 marks a step without an action.
                Step ``j`` can only be recalled if it has a stored successor (``j < T - 1``) at a
                different position: the final step and bumps (whose successor is ``s_j`` itself,
                visited, so Algorithm 3 could never take them) are never recalled. To make the last
                move recallable, pass the final state as one more step with action -1.
            success: ``R_success`` of Eq 16 (e.g. 1.0 if the episode reached full coverage).
            energy_efficiency: ``E_efficiency`` of Eq 16.
            path_length: ``PathLength`` of Eq 16.
            signature: float ``[D]``, the trajectory's Eq 15 vector (see the module docstring); D
                must match the stored ones.

        Returns:
            True if the trajectory was stored, False if the memory was full, ``replace`` is
            ``lighter`` and it weighed no more than the lowest stored weight.
        """
        states = torch.as_tensor(states).reshape(-1).long()
        positions = torch.as_tensor(positions).long()
        actions = torch.as_tensor(actions).reshape(-1).long()
        signature = torch.as_tensor(signature).reshape(-1).float()
        t = states.numel()
        if t < 1:
            raise ValueError("TrajectoryMemory.add: empty trajectory")
        if positions.shape != (t, 2):
            raise ValueError(
                f"TrajectoryMemory.add: positions must have shape [{t}, 2], "
                f"got {tuple(positions.shape)}"
            )
        if actions.numel() != t:
            raise ValueError(f"TrajectoryMemory.add: {t} states but {actions.numel()} actions")
        if bool(((actions < -1) | (actions >= NUM_ACTIONS)).any()):
            raise ValueError("TrajectoryMemory.add: actions must be in 0..3 (or -1 for none)")
        if len(self) and signature.numel() != self._signatures.shape[1]:
            raise ValueError(
                f"TrajectoryMemory.add: signature has {signature.numel()} numbers, stored ones "
                f"have {self._signatures.shape[1]}"
            )
        success, energy_efficiency = float(success), float(energy_efficiency)
        path_length = float(path_length)
        weight = float(path_weight(success, energy_efficiency, path_length, *self.mu))
        stats = torch.tensor(
            [success, energy_efficiency, path_length, weight],
            dtype=torch.float64,
            device=self.device,
        )
        dev = self.device
        item = (states.to(dev), positions.to(dev), actions.to(dev), signature.to(dev))
        if len(self) < self.capacity:
            self._states.append(item[0])
            self._positions.append(item[1])
            self._actions.append(item[2])
            if len(self) == 1:
                self._signatures = item[3][None].clone()
            else:
                self._signatures = torch.cat([self._signatures, item[3][None]])
            self._stats = torch.cat([self._stats, stats[None]])
        else:
            slot = int(torch.argmin(self._stats[:, 3]))  # first of the lowest weights
            if self.replace == "lighter" and not weight > float(self._stats[slot, 3]):
                return False
            self._states[slot], self._positions[slot], self._actions[slot] = item[:3]
            self._signatures[slot] = item[3]
            self._stats[slot] = stats
        self._padded = None
        return True

    def nearest(self, signatures: torch.Tensor, k: Optional[int] = None) -> torch.Tensor:
        """Slots of the ``k`` stored trajectories nearest to each query by Eq 15.

        Args:
            signatures: float ``[..., D]`` queries.
            k: how many (default ``retrieve_k``); capped at ``len(self)``.

        Returns:
            Long ``[..., min(k, len(self))]`` slot indices, nearest first; equal distances keep slot
            order (stable sort).
        """
        k = self.retrieve_k if k is None else int(k)
        k = min(k, len(self))
        signatures = torch.as_tensor(signatures).to(self._signatures)
        if len(self) == 0:
            shape = (*signatures.shape[:-1], 0)
            return torch.zeros(shape, dtype=torch.long, device=signatures.device)
        if signatures.shape[-1] != self._signatures.shape[1]:
            raise ValueError(
                f"TrajectoryMemory: query signature has {signatures.shape[-1]} numbers, stored "
                f"ones have {self._signatures.shape[1]}"
            )
        d = euclidean_distance(signatures[..., None, :], self._signatures)
        order = torch.sort(d, dim=-1, stable=True).indices
        return order[..., :k]

    def retrieve(self, signature: torch.Tensor, k: Optional[int] = None) -> list[Trajectory]:
        """The ``k`` stored trajectories nearest to ``signature`` by Eq 15, nearest first.

        Args:
            signature: float ``[D]``, the query.
            k: how many (default ``retrieve_k``); fewer if fewer are stored.
        """
        signature = torch.as_tensor(signature).reshape(-1)
        slots = self.nearest(signature, k)
        out = []
        for slot in slots.tolist():
            s, e, pl, w = self._stats[slot].tolist()
            dist = float(euclidean_distance(signature.to(self._signatures), self._signatures[slot]))
            out.append(
                Trajectory(
                    states=self._states[slot],
                    positions=self._positions[slot],
                    actions=self._actions[slot],
                    success=s,
                    energy_efficiency=e,
                    path_length=pl,
                    weight=w,
                    signature=self._signatures[slot],
                    distance=dist,
                )
            )
        return out

    def _padded_tensors(self, device: torch.device):
        """Stored trajectories padded to ``[n, L]``: states, actions, recall-candidate mask."""
        if self._padded is not None and self._padded[0] == device:
            return self._padded[1:]
        n = len(self)
        lmax = max(s.numel() for s in self._states)
        states = torch.zeros(n, lmax, dtype=torch.long)
        actions = torch.full((n, lmax), -1, dtype=torch.long)
        cand = torch.zeros(n, lmax, dtype=torch.bool)
        for i, (s, p, a) in enumerate(zip(self._states, self._positions, self._actions)):
            t = s.numel()
            states[i, :t] = s.cpu()
            actions[i, :t] = a.cpu()
            if t > 1:
                moved = (p[1:] != p[:-1]).any(-1).cpu()
                cand[i, : t - 1] = moved & (a[:-1].cpu() >= 0)
        padded = (states.to(device), actions.to(device), cand.to(device))
        self._padded = (device, *padded)
        return padded

    def state_dict(self) -> dict:
        """The whole memory as tensors and numbers (loads with ``torch.load(weights_only=True)``).

        The variable-length trajectories are concatenated, with their lengths in ``"lengths"``.
        """
        n = len(self)
        lengths = torch.tensor([s.numel() for s in self._states], dtype=torch.long)
        cat = lambda xs, empty: torch.cat(xs).cpu() if xs else empty  # noqa: E731
        return {
            "capacity": self.capacity,
            "mu1": self.mu[0],
            "mu2": self.mu[1],
            "mu3": self.mu[2],
            "retrieve_k": self.retrieve_k,
            "replace": REPLACE_RULES.index(self.replace),  # an index: the state holds numbers only
            "recalls": int(self.recalls),
            "size": n,
            "lengths": lengths,
            "states": cat(self._states, torch.zeros(0, dtype=torch.long)),
            "positions": cat(self._positions, torch.zeros(0, 2, dtype=torch.long)),
            "actions": cat(self._actions, torch.zeros(0, dtype=torch.long)),
            "signatures": self._signatures.cpu().clone(),
            "stats": self._stats.cpu().clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (capacity, mu and retrieve_k included)."""
        try:
            capacity = int(state["capacity"])
            mu = (float(state["mu1"]), float(state["mu2"]), float(state["mu3"]))
            retrieve_k = int(state["retrieve_k"])
            lengths = state["lengths"].long()
            states, positions, actions = state["states"], state["positions"], state["actions"]
            signatures, stats = state["signatures"], state["stats"]
            recalls = int(state["recalls"])
            # checkpoints from before the option kept the heavier trajectory ("lighter" rule)
            replace = REPLACE_RULES[int(state.get("replace", 1))]
        except (KeyError, TypeError, AttributeError, IndexError) as err:
            raise ValueError(
                f"TrajectoryMemory.load_state_dict: malformed state ({err!r})"
            ) from None
        n = lengths.numel()
        total = int(lengths.sum())
        if (
            n > capacity
            or states.numel() != total
            or actions.numel() != total
            or tuple(positions.shape) != (total, 2)
            or signatures.shape[0] != n
            or tuple(stats.shape) != (n, 4)
        ):
            raise ValueError("TrajectoryMemory.load_state_dict: inconsistent sizes in the state")
        path_weight(0.0, 0.0, 1.0, *mu)
        self.capacity, self.mu, self.retrieve_k, self.replace = capacity, mu, retrieve_k, replace
        self._clear()
        self.recalls = recalls
        dev = self.device
        split = lengths.tolist()
        self._states = [x.long().to(dev) for x in torch.split(states, split)] if n else []
        self._positions = [x.long().to(dev) for x in torch.split(positions, split)] if n else []
        self._actions = [x.long().to(dev) for x in torch.split(actions, split)] if n else []
        self._signatures = signatures.float().to(dev).clone()
        self._stats = stats.double().to(dev).clone()


# ----------------------------------------------------------------------------------------------
# Stagnation
# ----------------------------------------------------------------------------------------------


class StagnationDetector:
    """Batched local-stagnation test (the paper's "plateau in coverage" or "repeated transitions").

    One :meth:`update` per environment step. An environment is stagnating when

    - no new cell was visited in the last ``window`` steps: ``window`` consecutive updates with
      ``new_cell`` False (it fires on the ``window``-th, and stays on until a new cell), or
    - some transition key occurs more than ``repeat_limit`` times among the last ``window`` updates
      (it fires on the update that brings its count to ``repeat_limit + 1``).

    Negative keys mean "no transition" (e.g. the first step of an episode) and are never counted.
    All environments are updated together, so one ring-buffer position serves the whole batch.

    Args:
        batch: number of environments B.
        window: steps looked back (ours: 10).
        repeat_limit: allowed occurrences of one transition in the window (ours: 2).
        device: where the state lives.
    """

    def __init__(
        self,
        batch: int,
        window: int = 10,
        repeat_limit: int = 2,
        device: Union[str, torch.device, None] = None,
    ):
        if int(batch) < 1 or int(window) < 1 or int(repeat_limit) < 1:
            raise ValueError(
                f"StagnationDetector: batch, window and repeat_limit must be >= 1, got "
                f"{batch}, {window}, {repeat_limit}"
            )
        self.batch = int(batch)
        self.window = int(window)
        self.repeat_limit = int(repeat_limit)
        device = torch.device(device) if device is not None else torch.device("cpu")
        self.keys = torch.full((self.batch, self.window), -1, dtype=torch.long, device=device)
        self.since_new = torch.zeros(self.batch, dtype=torch.long, device=device)
        self.pointer = 0

    @property
    def device(self) -> torch.device:
        return self.keys.device

    def update(self, new_cell: torch.Tensor, transition_key: torch.Tensor) -> torch.Tensor:
        """Record one step of every environment and say which are stagnating.

        Args:
            new_cell: bool ``[B]``, this step entered a never-visited cell.
            transition_key: long ``[B]``, identifies the transition (we use ``state * 4 + action``);
                negative = none.

        Returns:
            Bool ``[B]``, stagnating after this step.
        """
        new_cell = torch.as_tensor(new_cell, device=self.device).reshape(-1).bool()
        key = torch.as_tensor(transition_key, device=self.device).reshape(-1).long()
        if new_cell.numel() != self.batch or key.numel() != self.batch:
            raise ValueError(
                f"StagnationDetector.update: expected {self.batch} values, got "
                f"{new_cell.numel()} and {key.numel()}"
            )
        if kernels.on(self.keys.device):  # the same in one compiled pass
            return kernels.stagnation_update(self, new_cell, key)
        self.since_new = torch.where(new_cell, torch.zeros_like(self.since_new), self.since_new + 1)
        self.keys[:, self.pointer] = key
        self.pointer = (self.pointer + 1) % self.window
        valid = self.keys >= 0
        same = (self.keys[:, :, None] == self.keys[:, None, :]) & valid[:, None, :]
        max_count = same.sum(-1).masked_fill(~valid, 0).amax(-1)  # [B]
        return (self.since_new >= self.window) | (max_count > self.repeat_limit)

    def reset(self, mask: Optional[torch.Tensor] = None) -> None:
        """Forget the history of the environments in ``mask`` (bool ``[B]``; None = all)."""
        if mask is None:
            self.keys.fill_(-1)
            self.since_new.zero_()
            return
        mask = torch.as_tensor(mask, device=self.device).reshape(-1).bool()
        self.keys[mask] = -1
        self.since_new[mask] = 0

    def state_dict(self) -> dict:
        """Tensors and numbers only (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "batch": self.batch,
            "window": self.window,
            "repeat_limit": self.repeat_limit,
            "pointer": self.pointer,
            "keys": self.keys.cpu().clone(),
            "since_new": self.since_new.cpu().clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (batch, window and repeat_limit included)."""
        keys = state["keys"].long()
        since_new = state["since_new"].long()
        batch, window = int(state["batch"]), int(state["window"])
        if tuple(keys.shape) != (batch, window) or tuple(since_new.shape) != (batch,):
            raise ValueError("StagnationDetector.load_state_dict: inconsistent sizes in the state")
        self.batch, self.window = batch, window
        self.repeat_limit = int(state["repeat_limit"])
        self.pointer = int(state["pointer"]) % window
        self.keys = keys.to(self.device).clone()
        self.since_new = since_new.to(self.device).clone()


# ----------------------------------------------------------------------------------------------
# Recall (Algorithm 3)
# ----------------------------------------------------------------------------------------------


def recall_actions(
    memory: TrajectoryMemory,
    current_states: torch.Tensor,
    stagnating: torch.Tensor,
    free_unvisited: torch.Tensor,
    signatures: torch.Tensor,
    match: Literal["first", "first_viable"] = "first",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Memory-guided recall, Algorithm 3, batched over environments.

    For each stagnating environment: retrieve the ``memory.retrieve_k`` trajectories nearest to its
    signature (Eq 15); find a step ``j`` of theirs whose state equals the current state exactly; the
    recalled action is the stored ``a_j`` (the move ``s_j -> s_{j+1}``), and it fires only if
    ``free_unvisited[b, a_j]`` (the successor is known free and not yet visited).

    When several steps match, ``match`` decides:

    - ``"first"`` (the literal reading, default): the first match decides, searching the nearest
      trajectory first and, within a trajectory, the earliest step; if its successor is not free
      and unvisited, nothing fires.
    - ``"first_viable"``: the first match whose successor is free and unvisited (fires more often).

    Only steps with a stored successor at another position can match (see
    :meth:`TrajectoryMemory.add`). Fired recalls are added to ``memory.recalls``.

    Args:
        memory: the trajectory memory.
        current_states: long ``[B]``, each environment's current state (same encoding as stored).
        stagnating: bool ``[B]``, from :class:`StagnationDetector`.
        free_unvisited: bool ``[B, 4]``, the neighbour in direction a (0 up, 1 down, 2 left,
            3 right) is known free and not yet visited.
        signatures: float ``[B, D]``, each environment's Eq 15 query vector.
        match: ``"first"`` or ``"first_viable"``, see above.

    Returns:
        ``(actions, fired)``: long ``[B]`` (the recalled action, -1 where nothing fired) and
        bool ``[B]``.
    """
    if match not in ("first", "first_viable"):
        raise ValueError(f"recall_actions: match must be 'first' or 'first_viable', got {match!r}")
    current_states = torch.as_tensor(current_states).reshape(-1).long()
    device = current_states.device
    b = current_states.numel()
    stagnating = torch.as_tensor(stagnating, device=device).reshape(-1).bool()
    free_unvisited = torch.as_tensor(free_unvisited, device=device).reshape(b, NUM_ACTIONS).bool()
    actions = torch.full((b,), -1, dtype=torch.long, device=device)
    fired = torch.zeros(b, dtype=torch.bool, device=device)
    if len(memory) == 0 or not bool(stagnating.any()):
        return actions, fired

    idx = stagnating.nonzero().squeeze(-1)  # [m]
    signatures = torch.as_tensor(signatures).reshape(b, -1)
    sig = signatures[idx.to(signatures.device)]
    slots = memory.nearest(sig).to(device)  # [m, k]
    states, stored_actions, cand = memory._padded_tensors(device)  # [n, L]
    m, k = slots.shape
    s_m = states[slots]  # [m, k, L]
    a_m = stored_actions[slots]
    hit = cand[slots] & (s_m == current_states[idx][:, None, None])
    viable = free_unvisited[idx].gather(1, a_m.clamp(min=0).reshape(m, -1)).reshape(m, k, -1)
    if match == "first_viable":
        hit = hit & viable
    hit = hit.reshape(m, -1)
    first = hit.int().argmax(-1, keepdim=True)  # argmax returns the first maximum
    any_hit = hit.any(-1)
    chosen = a_m.reshape(m, -1).gather(1, first).squeeze(-1)
    ok = any_hit & viable.reshape(m, -1).gather(1, first).squeeze(-1)
    actions[idx] = torch.where(ok, chosen, torch.full_like(chosen, -1))
    fired[idx] = ok
    memory.recalls += int(ok.sum())
    return actions, fired


class MemoryRecallModule(TensorDictModuleBase):
    """Algorithm 3 as a tensordict module that follows a Q-policy (the neural mode).

    Put it after the policy (and its exploration module) in a
    :class:`~tensordict.nn.TensorDictSequential`. Each call is one environment step: it updates the
    stagnation detector with the previous step's transition and ``new_cell`` flag, runs
    :func:`recall_actions` for the stagnating environments and, where a recall fires, overwrites
    the policy's action. The Q-policy is back in charge on the next step. It depends on keys only,
    not on an environment class.

    Keys read: ``action`` (integer ``[*B]`` or one-hot ``[*B, 4]``; written back in the same form
    and dtype), ``state`` (long), ``free_unvisited`` (bool ``[*B, 4]``), ``new_cell`` (bool: the
    step that led here entered a new cell; absent = True, e.g. on the first step), the signature
    (``signature`` key, or computed by ``signature_fn``) and, if present, ``is_init`` (torchrl's
    ``InitTracker``: True right after a reset, which clears that environment's stagnation history).
    Key written: ``recalled`` (bool ``[*B]``). The transition key fed to the detector is
    ``state * 4 + action`` of the previous step (the final action, recalled or not).

    Trajectories are fed with ``memory.add(...)`` by the training loop.

    Args:
        memory: the :class:`TrajectoryMemory`.
        detector: a :class:`StagnationDetector` whose ``batch`` is the number of environments.
        enabled: False makes the module a pass-through that writes ``recalled`` = False.
        match: see :func:`recall_actions`.
        signature_fn: optional callable ``tensordict -> float [*B, D]``, used instead of reading
            ``signature_key``.
        action_key, state_key, free_unvisited_key, new_cell_key, signature_key, init_key,
        recalled_key: the keys.
    """

    def __init__(
        self,
        memory: TrajectoryMemory,
        detector: StagnationDetector,
        *,
        enabled: bool = True,
        match: Literal["first", "first_viable"] = "first",
        signature_fn: Optional[Callable[[TensorDictBase], torch.Tensor]] = None,
        action_key="action",
        state_key="state",
        free_unvisited_key="free_unvisited",
        new_cell_key="new_cell",
        signature_key="signature",
        init_key="is_init",
        recalled_key="recalled",
    ):
        super().__init__()
        self.memory = memory
        self.detector = detector
        self.enabled = bool(enabled)
        self.match = match
        self.signature_fn = signature_fn
        self.action_key = action_key
        self.state_key = state_key
        self.free_unvisited_key = free_unvisited_key
        self.new_cell_key = new_cell_key
        self.signature_key = signature_key
        self.init_key = init_key
        self.recalled_key = recalled_key
        in_keys = [action_key, state_key, free_unvisited_key]
        if signature_fn is None:
            in_keys.append(signature_key)
        self.in_keys = in_keys
        self.out_keys = [action_key, recalled_key]
        # state * 4 + action of each environment's previous step (-1 = none yet)
        self.prev_key = torch.full((detector.batch,), -1, dtype=torch.long, device=detector.device)

    def reset(self, mask: Optional[torch.Tensor] = None) -> None:
        """Forget the stagnation history of the environments in ``mask`` (None = all)."""
        self.detector.reset(mask)
        if mask is None:
            self.prev_key.fill_(-1)
        else:
            mask = torch.as_tensor(mask, device=self.prev_key.device).reshape(-1).bool()
            self.prev_key[mask] = -1

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch_shape = tensordict.batch_size
        one_hot = action.ndim == len(batch_shape) + 1 and action.shape[-1] == NUM_ACTIONS
        if one_hot:
            flat_action = action.reshape(-1, NUM_ACTIONS).argmax(-1)
        else:
            flat_action = action.reshape(-1).long()
        b = flat_action.numel()
        device = flat_action.device
        if not self.enabled:
            off = torch.zeros(batch_shape, dtype=torch.bool, device=device)
            tensordict.set(self.recalled_key, off)
            return tensordict
        if b != self.detector.batch:
            raise ValueError(
                f"MemoryRecallModule: {b} environments in the tensordict, the detector has "
                f"{self.detector.batch}"
            )
        state = tensordict.get(self.state_key).reshape(-1).long()
        det_dev = self.detector.device
        new_cell = tensordict.get(self.new_cell_key, None)
        new_cell = (
            torch.ones(b, dtype=torch.bool, device=det_dev)
            if new_cell is None
            else new_cell.reshape(-1).bool().to(det_dev)
        )
        prev_key = self.prev_key
        is_init = tensordict.get(self.init_key, None)
        if is_init is not None:
            is_init = is_init.reshape(-1).bool().to(det_dev)
            if bool(is_init.any()):
                self.detector.reset(is_init)
                new_cell = new_cell | is_init  # the base counts as visited: a fresh start
                prev_key = torch.where(is_init, torch.full_like(prev_key, -1), prev_key)
        stagnating = self.detector.update(new_cell, prev_key).to(device)
        if len(self.memory) and bool(stagnating.any()):
            # the signature (possibly a pooled map) is only needed when a recall is attempted
            free_unvisited = tensordict.get(self.free_unvisited_key).reshape(b, NUM_ACTIONS)
            if self.signature_fn is not None:
                signatures = self.signature_fn(tensordict)
            else:
                signatures = tensordict.get(self.signature_key)
            signatures = signatures.reshape(b, -1)
            recalled, fired = recall_actions(
                self.memory, state, stagnating, free_unvisited, signatures, match=self.match
            )
        else:
            recalled = None
            fired = torch.zeros(b, dtype=torch.bool, device=device)
        final = flat_action if recalled is None else torch.where(fired, recalled, flat_action)
        self.prev_key = (state * NUM_ACTIONS + final).to(det_dev)
        if one_hot:
            recalled_one_hot = F.one_hot(final, NUM_ACTIONS).to(action.dtype)
            old = action.reshape(b, NUM_ACTIONS)
            new_action = torch.where(fired[:, None], recalled_one_hot, old).reshape(action.shape)
        else:
            new_action = final.to(action.dtype).reshape(action.shape)
        tensordict.set(self.action_key, new_action)
        tensordict.set(self.recalled_key, fired.reshape(batch_shape))
        return tensordict
