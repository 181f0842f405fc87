"""Prioritized experience replay of PERM-QN (paper Eqs 11-14, Algorithm 2; docs/spec.md#replay).

Three layers:

* Pure functions of the paper's equations: :func:`perm_priority` (Eqs 11-12),
  :func:`multi_step_return` (Eq 12), :func:`window_returns` (Eq 12 over whole rollouts, vectorized)
  and :func:`clip_priority` (the non-negativity Eq 13 needs).
* The tabular buffer of Algorithm 2, :class:`PERMReplayBuffer`, plus :class:`NStepPrioritizer`,
  which turns a stream of transitions of one episode into transitions carrying their Eq 11
  priority once the N rewards that follow them are known.
* The neural-mode torchrl components: :class:`PERMPrioritySampler` (Eq 13 in O(log n) with a sum
  tree), :class:`PERMWriter` (Algorithm 2's full-buffer rule) and :func:`make_perm_replay_buffer`,
  which wires them into a :class:`~torchrl.data.TensorDictReplayBuffer`.

Reading of Eq 12 (``R_multi = sum_{t=0}^{N} gamma^t R_t``): everywhere in this module ``n`` is the
*number of rewards* in the window, ``t = 0 .. n-1``, with ``t = 0`` the transition's own reward. The
printed upper limit ``N``, read literally, sums ``N + 1`` rewards, so the literal form is ``n = N + 1``;
docs/spec.md#replay ("the next N rewards") reads it as ``n = N``. Both are a choice of ``n`` in
the config. A window is cut after the first ``done`` (the done transition's reward is included) and at
the end of the available data; it is never bootstrapped with a value estimate, because the paper's
``R_multi`` is a plain discounted sum of rewards.

Every default value in this module is ours: the paper's parameter tables are not in the text we
implement.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import Sampler, Storage, Writer

from permqn.common.errors import InputError

Number = Union[int, float]
TensorOrNumber = Union[torch.Tensor, Number]

__all__ = [
    "perm_priority",
    "clip_priority",
    "multi_step_return",
    "window_returns",
    "PERMReplayBuffer",
    "NStepPrioritizer",
    "PERMPrioritySampler",
    "PERMWriter",
    "make_perm_replay_buffer",
]


# ----------------------------------------------------------------------------------------------
# Pure functions (Eqs 11-13)
# ----------------------------------------------------------------------------------------------


def _any_tensor(*values: Any) -> bool:
    return any(isinstance(v, torch.Tensor) for v in values)


def perm_priority(
    explored: TensorOrNumber,
    path_length: TensorOrNumber,
    multi_step_return: TensorOrNumber,
    step_count: TensorOrNumber,
    time_decay: TensorOrNumber,
    epsilon: TensorOrNumber,
) -> TensorOrNumber:
    """Priority of one transition, Eqs 11-12, implemented literally.

    ``P_i = (E_i + R_multi_i) * time_decay ** step_count_i + epsilon`` with the exploration
    efficiency ``E_i = explored_i / path_length_i`` (Eq 12). A path length of 0 (no move made yet,
    e.g. a first action that bumped) is treated as 1 so that ``E`` stays finite; negative path
    lengths are not meaningful and are not special-cased.

    The result can be negative (Eq 7's reward, hence ``R_multi``, can be); Eq 13 needs non-negative
    priorities, so pass the result through :func:`clip_priority` before sampling with it. The
    buffers of this module do that themselves.

    Args:
        explored: ``C``, the number of cells covered so far at this transition.
        path_length: path length so far at this transition (0 is treated as 1).
        multi_step_return: ``R_multi``, see :func:`multi_step_return` / :func:`window_returns`.
        step_count: ``StepCount_i``, actions taken in the episode at this transition.
        time_decay: ``TimeDecayFactor`` in (0, 1]; older-in-episode transitions get less priority.
        epsilon: the additive constant of Eq 11 (keeps every priority above 0 when the rest is 0).

    Returns:
        The priority, a float if every argument is a number, else a tensor (broadcast).
    """
    if _any_tensor(explored, path_length, multi_step_return, step_count, time_decay, epsilon):
        pl = torch.as_tensor(path_length)
        pl = torch.where(pl == 0, torch.ones_like(pl), pl)
        efficiency = torch.as_tensor(explored) / pl
        decay = torch.as_tensor(time_decay, dtype=torch.get_default_dtype()) ** torch.as_tensor(
            step_count
        )
        return (efficiency + multi_step_return) * decay + epsilon
    pl = 1 if path_length == 0 else path_length
    return (explored / pl + multi_step_return) * time_decay**step_count + epsilon


def clip_priority(priority: TensorOrNumber, epsilon: TensorOrNumber) -> TensorOrNumber:
    """Clip priorities from below at ``epsilon`` (docs/spec.md#replay: "a negative priority is clipped to epsilon").

    Eq 13 (``P_i / sum_j P_j``) is a probability only when every priority is non-negative and the
    sum is positive. Eq 11 can go negative (a negative multi-step reward), so a priority below
    ``epsilon`` -- negative, zero or merely tiny -- is raised to ``epsilon``: such a transition stays
    sampleable with the smallest probability, which keeps the paper's "low-priority experiences are
    never completely excluded". NaN is passed through unchanged (the buffers reject it).

    Args:
        priority: raw priorities (float or tensor).
        epsilon: the floor, > 0 (the same epsilon as Eq 11's).

    Returns:
        ``max(priority, epsilon)``, of the same kind as ``priority``.
    """
    if isinstance(priority, torch.Tensor):
        if isinstance(epsilon, torch.Tensor):
            return torch.maximum(priority, epsilon.to(priority.dtype))
        return torch.clamp_min(priority, epsilon)
    if isinstance(epsilon, torch.Tensor):
        return torch.clamp_min(epsilon, priority)
    if priority != priority:  # NaN
        return priority
    return max(priority, epsilon)


def multi_step_return(
    rewards: Union[torch.Tensor, Sequence[Number], Number], gamma: TensorOrNumber
) -> TensorOrNumber:
    """Multi-step reward of Eq 12: ``R_multi = sum_t gamma**t * R_t`` over the last dimension.

    ``rewards[..., t]`` is the reward ``t`` steps after the transition (``t = 0`` its own reward).
    The caller chooses the window: the next ``n`` rewards cut at the episode's end (see the module
    docstring for how ``n`` relates to the paper's ``N``); :func:`window_returns` builds all windows
    of a rollout at once.

    Args:
        rewards: a tensor ``[..., T]``, a sequence of numbers (one window) or a single number
            (a window of one reward, returned as is).
        gamma: discount factor in [0, 1]; a tensor ``gamma`` broadcasts against ``rewards[..., 0]``.

    Returns:
        A tensor of shape ``[...]`` for tensor input, else a float.
    """
    if isinstance(rewards, torch.Tensor) or isinstance(gamma, torch.Tensor):
        r = torch.as_tensor(rewards)
        if not r.is_floating_point():
            r = r.to(torch.get_default_dtype())
        if r.ndim == 0:
            r = r.unsqueeze(-1)
        t = torch.arange(r.shape[-1], dtype=r.dtype, device=r.device)
        g = torch.as_tensor(gamma, dtype=r.dtype, device=r.device)
        return (r * g.unsqueeze(-1) ** t).sum(-1)
    if isinstance(rewards, (int, float)):
        return float(rewards)
    return float(sum(gamma**t * float(r) for t, r in enumerate(rewards)))


def window_returns(
    rewards: torch.Tensor,
    done: Optional[torch.Tensor],
    gamma: TensorOrNumber,
    n: int,
) -> torch.Tensor:
    """Eq 12 for every step of a rollout at once: the ``n``-reward return starting at each ``t``.

    ``out[..., t] = sum_{k=0}^{n-1} gamma**k * rewards[..., t+k] * alive[..., t, k]`` where the window
    is cut after the first done at or after ``t`` (the done step's reward is included, later ones
    are not) and at the end of the time dimension (no bootstrapping: the paper's ``R_multi`` is a
    plain sum). ``n`` counts rewards, so ``n = 1`` gives the immediate reward; the paper's printed
    ``sum_{t=0}^{N}`` is ``n = N + 1`` (module docstring).

    The last ``n - 1`` steps of a rollout segment that did not end with a done get shortened
    windows; :class:`NStepPrioritizer` avoids that by waiting for the following rewards.

    Vectorized: a loop over the ``n`` offsets, never over ``T``.

    Args:
        rewards: ``[..., T]`` rewards (a trailing singleton reward dimension must be squeezed first).
        done: ``[..., T]`` bool (or 0/1) episode-end flags aligned with ``rewards``; ``None`` = none.
        gamma: discount factor in [0, 1] (float, or a tensor broadcasting against ``[...]``).
        n: number of rewards in each window, >= 1.

    Returns:
        A float tensor of the shape of ``rewards``.
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise InputError("window_returns", f"n must be an integer >= 1, got {n!r}")
    r = torch.as_tensor(rewards)
    if not r.is_floating_point():
        r = r.to(torch.get_default_dtype())
    if r.ndim == 0:
        raise InputError("window_returns", "rewards must have a time dimension [..., T]")
    if done is None:
        d = torch.zeros(r.shape, dtype=torch.bool, device=r.device)
    else:
        d = torch.as_tensor(done, device=r.device).to(torch.bool)
        if d.shape != r.shape:
            raise InputError(
                "window_returns", f"done shape {tuple(d.shape)} != rewards shape {tuple(r.shape)}"
            )
    g = torch.as_tensor(gamma, dtype=r.dtype, device=r.device).unsqueeze(-1)
    T = r.shape[-1]
    out = torch.zeros_like(r)
    alive = torch.ones_like(d)
    discount = torch.ones_like(g)
    for k in range(min(n, T)):
        # r_k[..., t] = rewards[..., t + k], zero past the end; the done padding is True so that
        # windows running off the end stay cut.
        r_k = torch.cat([r[..., k:], r.new_zeros(r.shape[:-1] + (k,))], dim=-1)
        d_k = torch.cat([d[..., k:], d.new_ones(d.shape[:-1] + (k,))], dim=-1)
        out = out + discount * r_k * alive
        alive = alive & ~d_k
        discount = discount * g
    return out


# ----------------------------------------------------------------------------------------------
# Algorithm 2's full-buffer rule, shared by the tabular buffer and the torchrl writer
# ----------------------------------------------------------------------------------------------


def _insert_slots(ranks: torch.Tensor, size: int, new: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Where each of a batch of new entries goes under Algorithm 2; updates ``ranks`` in place.

    While the buffer is not full, entries are appended in order. Once full, each further entry
    replaces the current lowest-ranked one if and only if its rank is strictly higher, otherwise it
    is dropped. Processing a batch this way one by one keeps exactly the highest ``capacity`` ranks
    among old and new entries, ties kept in favour of the older entry; this function computes that
    result in one shot (only the ``B`` lowest stored entries can be displaced by ``B`` new ones, so
    it costs one top-k over the buffer and a sort of ``2B`` values). An entry appended or inserted
    earlier in the same batch and displaced later in it gets -1, exactly as if it had been written
    and then overwritten. The freed slots go, lowest evicted rank first, to the surviving newcomers
    in arrival order; when newcomers displace each other within one batch the slot of a survivor
    may differ from one-by-one insertion (the stored set is the same).

    Args:
        ranks: float64 ``[capacity]`` ranks of the stored entries (the first ``size`` are valid).
        size: number of stored entries.
        new: float64 ``[B]`` ranks of the incoming entries, in arrival order.

    Returns:
        ``(slot, new_size)``: ``slot[b]`` is the storage slot of entry ``b`` or -1 when it is not
        stored; the slots of stored entries are distinct.
    """
    capacity = ranks.numel()
    B = new.numel()
    slot = torch.full((B,), -1, dtype=torch.long)
    k = min(capacity - size, B)
    appended_from = size
    if k > 0:
        slot[:k] = torch.arange(size, size + k)
        ranks[size : size + k] = new[:k]
        size += k
    rest = B - k
    if rest > 0:
        m = min(rest, capacity)
        low_vals, low_slots = torch.topk(ranks, m, largest=False)
        candidates = torch.cat([low_vals, new[k:]])
        # stable: among equal ranks the earlier candidate (stored before, or arrived earlier) wins
        order = torch.sort(candidates, descending=True, stable=True).indices
        keep, drop = order[:m], order[m:]
        # lowest freed slot to the earliest surviving newcomer, as one-by-one insertion would
        freed = low_slots[torch.sort(drop[drop < m]).values]
        incoming = torch.sort(keep[keep >= m]).values - m + k
        displaced_appended = (freed >= appended_from) & (freed < appended_from + k)
        slot[freed[displaced_appended] - appended_from] = -1
        slot[incoming] = freed
        ranks[freed] = new[incoming]
    return slot, size


def _check_priorities(priority: torch.Tensor, source: str) -> None:
    if not torch.isfinite(priority).all():
        raise InputError(source, "priorities must be finite (got NaN or inf)")


def _positive(value: Any, source: str, name: str, integer: bool = False) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool) if integer else isinstance(
        value, (int, float)
    ) and not isinstance(value, bool)
    if not ok or not value > 0:
        kind = "a positive integer" if integer else "a positive number"
        raise InputError(source, f"{name} must be {kind}, got {value!r}")


# ----------------------------------------------------------------------------------------------
# Tabular buffer (Algorithm 2)
# ----------------------------------------------------------------------------------------------


class PERMReplayBuffer:
    """The priority replay buffer of Algorithm 2, on plain torch tensors (the tabular agent's).

    Each entry is a transition ``(state, action, reward, next_state, done, priority)``. While the
    buffer is not full, new transitions are appended. When it is full, a new transition replaces
    the current lowest-priority entry only if its own priority is strictly higher, otherwise it is
    dropped (a tie keeps the stored one). Sampling follows Eq 13, ``P_i / sum_j P_j``, with
    replacement.

    Priorities below ``epsilon`` (Eq 11 can be negative) are clipped to ``epsilon`` on the way in
    (:func:`clip_priority`); ranking and sampling both use the clipped value, the one Eq 13 sees.

    Fields are stored with the dtype and trailing shape of the first batch added: dim 0 of every
    argument of :meth:`add` is the batch (a scalar is a batch of one), further dims are
    per-transition features (e.g. a state vector). Sampling uses :func:`torch.multinomial`, which
    limits ``capacity`` to 2**24 entries.

    Args:
        capacity: maximum number of transitions (ours, set from the config).
        generator: default random generator of :meth:`sample`.
        epsilon: priority floor (default 1e-6, ours); use the same value as Eq 11's epsilon.
    """

    FIELDS = ("state", "action", "reward", "next_state", "done", "priority")

    def __init__(
        self,
        capacity: int,
        generator: Optional[torch.Generator] = None,
        *,
        epsilon: float = 1e-6,
    ):
        _positive(capacity, "PERMReplayBuffer", "capacity", integer=True)
        _positive(epsilon, "PERMReplayBuffer", "epsilon")
        if capacity > 2**24:
            raise InputError("PERMReplayBuffer", f"capacity must be at most 2**24, got {capacity}")
        self.capacity = capacity
        self.generator = generator
        self.epsilon = float(epsilon)
        self._size = 0
        self._priority = torch.zeros(capacity, dtype=torch.float64)
        self._data: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return self._size

    def add(self, state, action, reward, next_state, done, priority) -> int:
        """Add one transition (scalars) or a batch (tensors whose dim 0 is the batch).

        Args:
            state: state(s); for the tabular agent the cell index.
            action: action(s), 0-3.
            reward: reward(s) of the transition.
            next_state: successor state(s).
            done: episode-end flag(s).
            priority: Eq 11 priority(ies), e.g. from :class:`NStepPrioritizer`; clipped to epsilon.

        Returns:
            How many of the given transitions were stored (the others were dropped by the
            full-buffer rule, or displaced by a later transition of the same batch).
        """
        p = torch.as_tensor(priority, dtype=torch.float64).detach().cpu()
        if p.ndim > 1:
            raise InputError("PERMReplayBuffer.add", "priority must be a scalar or a 1-D batch")
        single = p.ndim == 0
        p = p.reshape(-1)
        _check_priorities(p, "PERMReplayBuffer.add")
        p = clip_priority(p, self.epsilon)
        B = p.numel()
        if B == 0:
            return 0
        values = {}
        for name, value in zip(self.FIELDS[:-1], (state, action, reward, next_state, done)):
            v = torch.as_tensor(value).detach().cpu()
            if single:
                v = v.unsqueeze(0)
            if v.ndim == 0 or v.shape[0] != B:
                raise InputError(
                    "PERMReplayBuffer.add",
                    f"{name} has batch size {tuple(v.shape[:1])}, expected {B} (dim 0 is the batch)",
                )
            if name in self._data:
                stored = self._data[name]
                if v.shape[1:] != stored.shape[1:]:
                    raise InputError(
                        "PERMReplayBuffer.add",
                        f"{name} has per-transition shape {tuple(v.shape[1:])}, the buffer stores "
                        f"{tuple(stored.shape[1:])}",
                    )
                v = v.to(stored.dtype)
            values[name] = v
        if not self._data:
            for name, v in values.items():
                self._data[name] = torch.zeros((self.capacity,) + v.shape[1:], dtype=v.dtype)
        slot, self._size = _insert_slots(self._priority, self._size, p)
        written = slot >= 0
        for name, v in values.items():
            self._data[name][slot[written]] = v[written]
        return int(written.sum())

    def probabilities(self) -> torch.Tensor:
        """Eq 13 sampling probabilities ``P_i / sum_j P_j`` of the stored entries (float64 ``[len]``)."""
        p = self._priority[: self._size]
        if self._size == 0:
            return p.clone()
        return p / p.sum()

    def sample(
        self, batch_size: int, generator: Optional[torch.Generator] = None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Draw ``batch_size`` entries with replacement, with the probabilities of Eq 13.

        Args:
            batch_size: number of draws.
            generator: random generator; defaults to the one given at construction.

        Returns:
            ``(indices, probs, batch)``: buffer indices (long ``[B]``), their Eq 13 probabilities
            (float64 ``[B]``, the ``P_i`` of Eq 14) and a dict of the sampled fields
            (``state``, ``action``, ``reward``, ``next_state``, ``done``, ``priority``).
        """
        if self._size == 0:
            raise RuntimeError("cannot sample from an empty PERMReplayBuffer")
        _positive(batch_size, "PERMReplayBuffer.sample", "batch_size", integer=True)
        probs_all = self.probabilities()
        gen = generator if generator is not None else self.generator
        index = torch.multinomial(probs_all, batch_size, replacement=True, generator=gen)
        batch = {name: data[index] for name, data in self._data.items()}
        batch["priority"] = self._priority[index].clone()
        return index, probs_all[index], batch

    def state_dict(self) -> dict[str, Any]:
        """Contents as tensors and ints only (safe for ``torch.load(weights_only=True)``)."""
        return {
            "capacity": self.capacity,
            "size": self._size,
            "priority": self._priority.clone(),
            "data": {name: data.clone() for name, data in self._data.items()},
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; the capacity must match this buffer's."""
        if int(state_dict["capacity"]) != self.capacity:
            raise InputError(
                "PERMReplayBuffer",
                f"state has capacity {int(state_dict['capacity'])}, this buffer {self.capacity}",
            )
        self._size = int(state_dict["size"])
        self._priority = state_dict["priority"].to(torch.float64).clone()
        self._data = {name: data.clone() for name, data in state_dict["data"].items()}


class NStepPrioritizer:
    """Give each transition of one episode its Eq 11 priority once its Eq 12 window is known.

    Transitions are pushed in episode order. The priority of transition ``i`` needs
    ``R_multi_i = sum_{k=0}^{n-1} gamma**k * R_{i+k}`` (``n`` rewards starting with its own; see the
    module docstring for ``n`` versus the paper's ``N``), so transition ``i`` is released when
    transition ``i + n - 1`` is pushed. A pushed transition with ``done`` releases every pending one
    with its window cut there (the done reward included). :meth:`flush` releases the rest with the
    windows they have (use it when an episode is truncated or a rollout stops without a done). No
    bootstrapping is done (the paper's ``R_multi`` is a plain sum).

    Each released transition is a dict with the keys of :meth:`PERMReplayBuffer.add`, so
    ``buffer.add(**t)`` stores it. Its ``priority`` is
    ``clip_priority(perm_priority(explored_i, path_length_i, R_multi_i, step_count_i, time_decay,
    epsilon), epsilon)``, with ``explored``, ``path_length`` and ``step_count`` the values pushed with
    transition ``i`` itself (we push the values after the step, i.e. the transition's outcome).

    One instance serves one episode stream; a batched environment needs one per robot.

    Args:
        n: number of rewards in each window (>= 1).
        gamma: Eq 12 discount factor.
        time_decay: Eq 11 TimeDecayFactor.
        epsilon: Eq 11 epsilon, also the clip floor.
    """

    def __init__(self, n: int, gamma: float, time_decay: float, epsilon: float):
        _positive(n, "NStepPrioritizer", "n", integer=True)
        _positive(epsilon, "NStepPrioritizer", "epsilon")
        self.n = n
        self.gamma = float(gamma)
        self.time_decay = float(time_decay)
        self.epsilon = float(epsilon)
        self._pending: collections.deque = collections.deque()

    def __len__(self) -> int:
        """Number of pushed transitions still waiting for their window."""
        return len(self._pending)

    def push(
        self,
        state,
        action,
        reward: float,
        next_state,
        done: bool,
        explored: float,
        path_length: float,
        step_count: int,
    ) -> list[dict[str, Any]]:
        """Push the next transition of the episode.

        Args:
            state, action, reward, next_state, done: the transition.
            explored: cells covered so far (Eq 12's ``C``) at this transition.
            path_length: path length so far at this transition (0 is treated as 1).
            step_count: actions taken so far in the episode at this transition.

        Returns:
            The transitions (oldest first) whose priority became computable, possibly none.
        """
        self._pending.append(
            dict(
                state=state,
                action=action,
                reward=float(reward),
                next_state=next_state,
                done=bool(done),
                explored=explored,
                path_length=path_length,
                step_count=step_count,
            )
        )
        if bool(done):
            return self.flush()
        if len(self._pending) == self.n:
            return [self._release()]
        return []

    def flush(self) -> list[dict[str, Any]]:
        """Release every pending transition with its window cut at the last pushed one."""
        out = []
        while self._pending:
            out.append(self._release())
        return out

    def _release(self) -> dict[str, Any]:
        rewards = [t["reward"] for t in list(self._pending)[: self.n]]
        t = self._pending.popleft()
        r_multi = multi_step_return(rewards, self.gamma)
        p = perm_priority(
            t["explored"], t["path_length"], r_multi, t["step_count"], self.time_decay, self.epsilon
        )
        return dict(
            state=t["state"],
            action=t["action"],
            reward=t["reward"],
            next_state=t["next_state"],
            done=t["done"],
            priority=float(clip_priority(p, self.epsilon)),
        )


# ----------------------------------------------------------------------------------------------
# torchrl components (neural mode)
# ----------------------------------------------------------------------------------------------


class _SumMinTree:
    """Array-backed sum and min segment trees over ``capacity`` leaves (float64, vectorized).

    torchrl's C++ segment trees (``torchrl._torchrl``) would do, but the extension shipped with
    torchrl 0.14.1 does not load against torch 2.13 (undefined symbol), so this is a small torch
    implementation: a point update costs O(log n) per level-vectorized batch, a prefix-sum search
    descends log n levels for a whole batch at once. Internal nodes are recomputed from their
    children (never incremented), so sums do not drift.
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._leaf0 = 1 << max(0, (capacity - 1).bit_length())
        self._depth = self._leaf0.bit_length() - 1
        self.clear()

    def clear(self) -> None:
        self._sum = torch.zeros(2 * self._leaf0, dtype=torch.float64)
        self._min = torch.full((2 * self._leaf0,), float("inf"), dtype=torch.float64)

    @property
    def total(self) -> float:
        return float(self._sum[1])

    @property
    def minimum(self) -> float:
        return float(self._min[1])

    def leaves(self, index: torch.Tensor) -> torch.Tensor:
        return self._sum[index + self._leaf0]

    def set(self, index: torch.Tensor, value: torch.Tensor, min_value: torch.Tensor) -> None:
        """Set leaves; ``index`` must be unique."""
        node = index + self._leaf0
        self._sum[node] = value
        self._min[node] = min_value
        for _ in range(self._depth):
            node = torch.unique(node // 2)
            self._sum[node] = self._sum[2 * node] + self._sum[2 * node + 1]
            self._min[node] = torch.minimum(self._min[2 * node], self._min[2 * node + 1])

    def rebuild(self, value: torch.Tensor, min_value: torch.Tensor) -> None:
        """Set all leaves from ``[capacity]`` tensors and recompute every internal node."""
        self.clear()
        self._sum[self._leaf0 : self._leaf0 + self.capacity] = value
        self._min[self._leaf0 : self._leaf0 + self.capacity] = min_value
        lo = self._leaf0 // 2
        while lo >= 1:
            self._sum[lo : 2 * lo] = self._sum[2 * lo : 4 * lo : 2] + self._sum[2 * lo + 1 : 4 * lo : 2]
            self._min[lo : 2 * lo] = torch.minimum(
                self._min[2 * lo : 4 * lo : 2], self._min[2 * lo + 1 : 4 * lo : 2]
            )
            lo //= 2

    def find(self, mass: torch.Tensor) -> torch.Tensor:
        """Leaf ``i`` with ``prefix(i) <= mass < prefix(i+1)`` for each mass in ``[0, total)``.

        Never returns a zero-weight leaf while ``total > 0``: at each node the search only enters a
        child with positive sum, which guards against round-off at the right edge.
        """
        node = torch.ones(mass.shape, dtype=torch.long)
        for _ in range(self._depth):
            left = 2 * node
            s_left = self._sum[left]
            s_right = self._sum[left + 1]
            go_right = (s_left <= 0) | ((mass >= s_left) & (s_right > 0))
            mass = torch.where(go_right, mass - s_left, mass)
            node = left + go_right.long()
        return node - self._leaf0


def _flat_index(index: Any) -> torch.Tensor:
    if isinstance(index, tuple):
        raise RuntimeError("PERM replay components support 1-D storages only (got an N-d index)")
    index = torch.as_tensor(index, dtype=torch.long).cpu()
    if index.ndim > 1:
        raise RuntimeError("PERM replay components support 1-D storages only (got an N-d index)")
    return index.reshape(-1)


def _last_unique(index: torch.Tensor, *values: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Deduplicate ``index`` keeping the last occurrence (what a sequential write would leave)."""
    if index.numel() <= 1:
        return (index, *values)
    rev = torch.flip(torch.arange(index.numel()), [0])
    uniq, inverse = torch.unique(index[rev], return_inverse=True)
    first_in_rev = torch.full((uniq.numel(),), index.numel(), dtype=torch.long)
    first_in_rev.scatter_reduce_(0, inverse, torch.arange(index.numel()), reduce="amin")
    pos = rev[first_in_rev]
    return (index[pos], *(v[pos] for v in values))


class PERMPrioritySampler(Sampler):
    """Eq 13 sampling for a torchrl replay buffer: ``P(i) = P_i / sum_j P_j``, O(log n) per draw.

    Where the priority comes from: the paper's priority (Eq 11) is computed by the collector-side
    code and stored with each transition under ``priority_key`` before ``rb.extend``. torchrl's
    writers call ``rb.mark_update(index)`` right after writing (that call carries the storage;
    ``sampler.extend(index)``, which follows, does not), so this sampler reads the stored priority of
    every written index in :meth:`mark_update` and puts it in its sum tree. Overwriting an index
    (ring-buffer wrap-around, or :class:`PERMWriter` replacing the lowest entry) therefore replaces
    the old priority with the new one, and resets the entry's TD error to 0. Negative or tiny
    priorities are clipped to ``epsilon`` (:func:`clip_priority`). (torchrl's own
    ``PrioritizedSampler`` gives new entries the running max priority in ``mark_update`` and relies on
    ``TensorDictReplayBuffer.extend`` to push ``data[rb.priority_key]`` through ``update_priority``;
    here ``update_priority`` means a TD-error update instead, see below.)

    Options, off by default:

    * ``td_error_mix``: the sampled priority becomes ``clip(P_i + td_error_mix * |delta_i|)`` where
      ``delta_i`` is the last TD error given to ``rb.update_priority(index, td_error)`` for that
      entry (0 until then). With 0 the priority is the paper's alone and ``update_priority`` has no
      effect on sampling.
    * ``importance_weights``: write ``priority_weight = (N * P(i)) ** -beta / max_j (...)`` (the
      usual PER correction, normalized by the largest weight) into the sample info, which torchrl's
      ``DQNLoss`` uses. Off: no weight is written, as in the paper.

    ``sample`` returns ``(index, info)`` with ``info["probability"]`` = Eq 13's ``P(i)`` (float32),
    which lands in the sampled TensorDict as ``"probability"``.

    The C++ segment trees of torchrl do not load in this environment (see :class:`_SumMinTree`),
    so the trees are a vectorized torch implementation. Only 1-D storages are supported.

    Args:
        max_capacity: the storage's capacity.
        priority_key: key of the stored Eq 11 priority (default ``"priority"``).
        epsilon: priority floor, > 0 (default 1e-6, ours; use Eq 11's epsilon).
        td_error_mix: weight of ``|td_error|`` added to the priority (default 0, off).
        importance_weights: write ``priority_weight`` (default off).
        beta: importance-sampling exponent (default 0.4, ours, the common PER value).
    """

    def __init__(
        self,
        max_capacity: int,
        *,
        priority_key: Union[str, tuple] = "priority",
        epsilon: float = 1e-6,
        td_error_mix: float = 0.0,
        importance_weights: bool = False,
        beta: float = 0.4,
    ):
        _positive(max_capacity, "PERMPrioritySampler", "max_capacity", integer=True)
        _positive(epsilon, "PERMPrioritySampler", "epsilon")
        if not isinstance(td_error_mix, (int, float)) or td_error_mix < 0:
            raise InputError(
                "PERMPrioritySampler", f"td_error_mix must be a number >= 0, got {td_error_mix!r}"
            )
        if not isinstance(beta, (int, float)) or beta < 0:
            raise InputError("PERMPrioritySampler", f"beta must be a number >= 0, got {beta!r}")
        self.max_capacity = max_capacity
        self.priority_key = priority_key
        self.epsilon = float(epsilon)
        self.td_error_mix = float(td_error_mix)
        self.importance_weights = bool(importance_weights)
        self.beta = float(beta)
        self._tree = _SumMinTree(max_capacity)
        self._empty()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_capacity={self.max_capacity}, priority_key="
            f"{self.priority_key!r}, epsilon={self.epsilon}, td_error_mix={self.td_error_mix}, "
            f"importance_weights={self.importance_weights})"
        )

    def _empty(self) -> None:
        self._base = torch.zeros(self.max_capacity, dtype=torch.float64)
        self._td = torch.zeros(self.max_capacity, dtype=torch.float64)
        self._written = torch.zeros(self.max_capacity, dtype=torch.bool)
        self._tree.clear()

    def _leaf_values(self, index: torch.Tensor) -> torch.Tensor:
        return clip_priority(self._base[index] + self.td_error_mix * self._td[index], self.epsilon)

    def _refresh(self, index: torch.Tensor) -> None:
        value = self._leaf_values(index)
        self._tree.set(index, value, value)

    def _check_index(self, index: torch.Tensor) -> torch.Tensor:
        if index.numel() and int(index.max()) >= self.max_capacity:
            raise IndexError(f"index {int(index.max())} out of range for capacity {self.max_capacity}")
        return index

    # -- writes ---------------------------------------------------------------------------------

    def set_priority(self, index: Any, priority: Any) -> None:
        """Set the paper priority (Eq 11) of stored entries directly, resetting their TD error.

        :meth:`mark_update` calls this with the priorities it reads from the storage; call it
        yourself only to recompute priorities in place.
        """
        index = _flat_index(index)
        p = torch.as_tensor(priority, dtype=torch.float64).detach().cpu().reshape(-1)
        if p.numel() == 1 and index.numel() != 1:
            p = p.expand(index.numel())
        if p.numel() != index.numel():
            raise RuntimeError(f"{p.numel()} priorities for {index.numel()} indices")
        valid = index >= 0
        index, p = self._check_index(index[valid]), p[valid]
        if index.numel() == 0:
            return
        _check_priorities(p, "PERMPrioritySampler")
        index, p = _last_unique(index, p)
        self._base[index] = p
        self._td[index] = 0.0
        self._written[index] = True
        self._refresh(index)

    def mark_update(self, index: Any, *, storage: Optional[Storage] = None) -> None:
        """Read the priorities of freshly written indices from ``storage`` (negative = not written)."""
        index = _flat_index(index)
        index = index[index >= 0]
        if index.numel() == 0:
            return
        if storage is None:
            raise RuntimeError(
                "PERMPrioritySampler.mark_update needs the storage to read the priorities from"
            )
        data = storage.get(index)
        if not isinstance(data, TensorDictBase):
            raise RuntimeError("PERMPrioritySampler needs a TensorDict storage")
        priority = data.get(self.priority_key, None)
        if priority is None:
            raise KeyError(
                f"the stored data has no {self.priority_key!r} entry: write the Eq 11 priority "
                "(perm_priority / NStepPrioritizer) into the TensorDict before rb.extend, or set "
                "priority_key"
            )
        priority = priority.reshape(index.numel(), -1)
        if priority.shape[1] != 1:
            raise RuntimeError(
                f"expected one priority per transition under {self.priority_key!r}, got shape "
                f"{tuple(data.get(self.priority_key).shape)}"
            )
        self.set_priority(index, priority[:, 0])

    def add(self, index: int) -> None:
        """Nothing to do: the priority was read in :meth:`mark_update`, called by the writer."""
        return

    def extend(self, index: torch.Tensor) -> None:
        """Nothing to do: the priorities were read in :meth:`mark_update`, called by the writer."""
        return

    def update_priority(
        self, index: Any, priority: Any, *, storage: Optional[Storage] = None
    ) -> None:
        """Record TD errors for sampled entries (``rb.update_priority(batch["index"], td_error)``).

        Only their absolute value is kept, and it changes the sampled priority only when
        ``td_error_mix > 0``. Indices < 0 are ignored; for repeated indices the last value wins.
        An entry overwritten since it was sampled gets the stale TD error (as in torchrl's PER).
        """
        index = _flat_index(index)
        td = torch.as_tensor(priority, dtype=torch.float64).detach().cpu().reshape(-1)
        if td.numel() == 1 and index.numel() != 1:
            td = td.expand(index.numel())
        if td.numel() != index.numel():
            raise RuntimeError(f"{td.numel()} TD errors for {index.numel()} indices")
        valid = index >= 0
        index, td = self._check_index(index[valid]), td[valid]
        if index.numel() == 0:
            return
        if not torch.isfinite(td).all():
            raise RuntimeError("update_priority got a non-finite TD error")
        index, td = _last_unique(index, td)
        keep = self._written[index]
        index, td = index[keep], td[keep]
        self._td[index] = td.abs()
        if self.td_error_mix != 0.0 and index.numel():
            self._refresh(index)

    # -- reads ----------------------------------------------------------------------------------

    def priorities(self, index: Optional[Any] = None) -> torch.Tensor:
        """Current sampling priorities (the tree's leaves); all written ones if ``index`` is None."""
        if index is None:
            index = torch.nonzero(self._written).reshape(-1)
        return self._tree.leaves(_flat_index(index)).clone()

    @property
    def total_priority(self) -> float:
        """``sum_j P_j``, the denominator of Eq 13 (the sum tree's root)."""
        return self._tree.total

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """Draw ``batch_size`` indices with replacement with Eq 13's probabilities."""
        if getattr(storage, "ndim", 1) > 1:
            raise RuntimeError("PERMPrioritySampler supports 1-D storages only")
        if len(storage) == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        total = self._tree.total
        if not total > 0:
            raise RuntimeError(
                "PERMPrioritySampler has no priorities: was the data written by a writer that calls "
                "mark_update (every torchrl writer and PERMWriter do)?"
            )
        mass = torch.rand(batch_size, generator=self._rng, dtype=torch.float64) * total
        index = self._tree.find(mass)
        leaf = self._tree.leaves(index)
        info = {"probability": (leaf / total).to(torch.float32)}
        if self.importance_weights:
            # (N P(i))^-beta / max_j (N P(j))^-beta == (p_i / p_min)^-beta
            info["priority_weight"] = (leaf / self._tree.minimum).pow(-self.beta).to(torch.float32)
        return index, info

    # -- persistence ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The per-entry state (tensors and an int); the options stay those of the constructor."""
        return {
            "max_capacity": self.max_capacity,
            "base": self._base.clone(),
            "td": self._td.clone(),
            "written": self._written.clone(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` and rebuild the trees (with this sampler's options)."""
        if int(state_dict["max_capacity"]) != self.max_capacity:
            raise RuntimeError(
                f"sampler state has capacity {int(state_dict['max_capacity'])}, this sampler "
                f"{self.max_capacity}"
            )
        self._base = state_dict["base"].to(torch.float64).clone()
        self._td = state_dict["td"].to(torch.float64).clone()
        self._written = state_dict["written"].to(torch.bool).clone()
        value = torch.where(self._written, self._leaf_values(torch.arange(self.max_capacity)), 0.0)
        min_value = torch.where(self._written, value, float("inf"))
        self._tree.rebuild(value, min_value)

    def dumps(self, path) -> None:
        """Save to directory ``path`` (``perm_sampler.pt``, loadable with ``weights_only=True``)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "perm_sampler.pt")

    def loads(self, path) -> None:
        """Load what :meth:`dumps` saved in directory ``path``."""
        self.load_state_dict(torch.load(Path(path) / "perm_sampler.pt", weights_only=True))


class PERMWriter(Writer):
    """Algorithm 2's full-buffer rule as a torchrl writer.

    While the storage is not full, entries are appended. When full, a new entry replaces the stored
    entry of lowest priority only if its own priority (``rank_key``) is strictly higher; otherwise it
    is dropped and gets index -1 (torchrl's convention for "not written").

    torchrl's :class:`~torchrl.data.TensorDictMaxValueWriter` implements the same rule (a heap, one
    Python step per transition), but its ``state_dict``/``load_state_dict`` raise
    ``NotImplementedError``, so a buffer using it cannot be checkpointed with ``rb.state_dict()``.
    This writer keeps the ranks in a tensor, handles a batch in one vectorized step with the same
    result as one-by-one insertion (see :func:`_insert_slots`) and supports ``state_dict`` and
    ``dumps``/``loads``.

    Args:
        rank_key: key of the priority to rank by (one value per transition).
        epsilon: when given, ranks are clipped at ``epsilon`` like the sampler's priorities, so
            "lowest priority" means the same thing to the writer and the sampler.
    """

    def __init__(
        self,
        rank_key: Union[str, tuple] = "priority",
        epsilon: Optional[float] = None,
        compilable: bool = False,
    ):
        super().__init__(compilable=compilable)
        self.rank_key = rank_key
        self.epsilon = epsilon
        self._ranks: Optional[torch.Tensor] = None
        self._size = 0
        self._write_count = 0

    def register_storage(self, storage: Storage) -> None:
        if storage.ndim > 1:
            raise ValueError("PERMWriter supports 1-D storages only")
        super().register_storage(storage)
        self._ranks = torch.zeros(storage.max_size, dtype=torch.float64)

    @property
    def _cursor(self) -> int:
        return self._size % self._storage.max_size

    def _rank_of(self, data: TensorDictBase) -> torch.Tensor:
        rank = data.get(self.rank_key, None)
        if rank is None:
            raise KeyError(f"PERMWriter: the data has no {self.rank_key!r} entry to rank by")
        rank = torch.as_tensor(rank, dtype=torch.float64).detach().cpu().reshape(data.shape[0], -1)
        if rank.shape[1] != 1:
            raise RuntimeError(f"PERMWriter expects one {self.rank_key!r} value per transition")
        rank = rank[:, 0]
        _check_priorities(rank, "PERMWriter")
        if self.epsilon is not None:
            rank = clip_priority(rank, self.epsilon)
        return rank

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Write a ``[B]`` batch; returns the storage index of each entry, -1 where dropped."""
        if not isinstance(data, TensorDictBase) or data.batch_dims != 1:
            raise RuntimeError("PERMWriter.extend expects a TensorDict with one batch dimension")
        slot, self._size = _insert_slots(self._ranks, self._size, self._rank_of(data))
        written = slot >= 0
        if written.any():
            target = slot[written]
            self._storage.set(target, data[written.to(data.device)] if not written.all() else data)
            self._write_count += int(written.sum())
            for ent in self._storage._attached_entities_iter():
                ent.mark_update(target)
        return slot

    def add(self, data: TensorDictBase) -> int:
        """Write one transition (batch size ``[]``); returns its index or -1 when dropped."""
        return int(self.extend(data.unsqueeze(0))[0])

    def _empty(self, empty_write_count: bool = True) -> None:
        if self._ranks is not None:
            self._ranks.zero_()
        self._size = 0
        if empty_write_count:
            self._write_count = 0

    def state_dict(self) -> dict[str, Any]:
        return {"ranks": self._ranks.clone(), "size": self._size, "write_count": self._write_count}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._ranks = state_dict["ranks"].to(torch.float64).clone()
        self._size = int(state_dict["size"])
        self._write_count = int(state_dict["write_count"])

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "perm_writer.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "perm_writer.pt", weights_only=True))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(rank_key={self.rank_key!r}, size={self._size})"


def make_perm_replay_buffer(
    capacity: int,
    batch_size: int,
    priority_key: Union[str, tuple] = "priority",
    storage: Union[str, Storage] = "lazy_tensor",
    *,
    generator: Optional[torch.Generator] = None,
    **sampler_opts: Any,
) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` with PERM's prioritized replay.

    Storage + :class:`PERMWriter` (Algorithm 2's full-buffer rule, ranked by ``priority_key``) +
    :class:`PERMPrioritySampler` (Eq 13). The data given to ``rb.extend`` must carry the Eq 11
    priority under ``priority_key``. The buffer's own ``priority_key`` is ``"td_error"``: what
    ``rb.update_priority(index, value)`` receives is a TD error (see
    :class:`PERMPrioritySampler`), and data extended with a ``"td_error"`` entry records it.

    Args:
        capacity: number of transitions.
        batch_size: default sample size.
        priority_key: where the Eq 11 priority lives in the data.
        storage: ``"lazy_tensor"`` (memory), ``"lazy_memmap"`` (disk-backed) or a 1-D
            :class:`~torchrl.data.replay_buffers.Storage` of size ``capacity``.
        generator: random generator of the buffer (seeds sampling).
        **sampler_opts: :class:`PERMPrioritySampler` options (``epsilon``, ``td_error_mix``,
            ``importance_weights``, ``beta``).
    """
    _positive(capacity, "make_perm_replay_buffer", "capacity", integer=True)
    _positive(batch_size, "make_perm_replay_buffer", "batch_size", integer=True)
    if isinstance(storage, Storage):
        if storage.max_size != capacity:
            raise InputError(
                "make_perm_replay_buffer",
                f"storage has max_size {storage.max_size}, capacity is {capacity}",
            )
        storage_obj = storage
    elif storage == "lazy_tensor":
        storage_obj = LazyTensorStorage(capacity)
    elif storage == "lazy_memmap":
        storage_obj = LazyMemmapStorage(capacity)
    else:
        raise InputError(
            "make_perm_replay_buffer",
            f"storage must be 'lazy_tensor', 'lazy_memmap' or a Storage, got {storage!r}",
        )
    sampler = PERMPrioritySampler(capacity, priority_key=priority_key, **sampler_opts)
    writer = PERMWriter(rank_key=priority_key, epsilon=sampler.epsilon)
    return TensorDictReplayBuffer(
        storage=storage_obj,
        sampler=sampler,
        writer=writer,
        batch_size=batch_size,
        priority_key="td_error",
        generator=generator,
    )
