"""Replay of the DQN: the buffer of ``replay.sampler`` and the transitions written to it.

* :func:`make_replay_buffer` -- ``perm`` (the paper's Eq 11 priority through
  :func:`permqn.paper.replay.make_perm_replay_buffer`), ``td`` (torchrl's ``PrioritizedSampler`` on
  |TD error|) or ``uniform``.
* :func:`transitions` -- the ``[B * T]`` rows of a collected batch to store: the keys the loss needs,
  n-step windows (:func:`n_step_transitions`) and the priority (:func:`transition_priorities`, Eq 11).
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase


#: Keys a stored transition keeps (what DQNLoss needs, plus the replay priority).
TRANSITION_KEYS = (
    "observation", "action", ("next", "observation"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"),
)


#: Base priority of the ``td`` sampler's fallback (see :func:`make_replay_buffer`); ours.
TD_FALLBACK_BASE = 0.1


def make_replay_buffer(replay_cfg, seed: int = 0):
    """The replay buffer of ``replay.sampler``.

    * ``perm``: :func:`permqn.paper.replay.make_perm_replay_buffer` (Eq 11 priority stored under
      ``"priority"``, Eq 13 sampling, Algorithm 2's full-buffer rule; ``replay.td_error_mix`` and
      ``replay.importance_weights`` as documented there).
    * ``td``: torchrl's ``PrioritizedSampler`` (alpha 0.6, beta 0.4, |TD error| priorities). It needs
      torchrl's C++ segment trees; where they are not available (as in our build) the fallback is
      :class:`permqn.paper.replay.PERMPrioritySampler` with a constant stored priority
      :data:`TD_FALLBACK_BASE` and ``td_error_mix = 1``, i.e. sampling proportional to
      ``0.1 + |TD error|`` (alpha 1), with a ring-buffer writer.
    * ``uniform``: ring buffer, uniform sampling.

    Returns:
        ``(buffer, kind)`` where ``kind`` is ``"perm"``, ``"td"``, ``"td_fallback"`` or ``"uniform"``.
    """
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    gen = torch.Generator().manual_seed(int(seed))
    cap, bs = int(replay_cfg.capacity), int(replay_cfg.batch_size)
    if replay_cfg.sampler == "perm":
        from permqn.paper.replay import make_perm_replay_buffer

        rb = make_perm_replay_buffer(
            cap, bs, generator=gen, epsilon=replay_cfg.epsilon, td_error_mix=replay_cfg.td_error_mix,
            importance_weights=replay_cfg.importance_weights,
        )
        return rb, "perm"
    if replay_cfg.sampler == "td":
        try:
            from torchrl.data import PrioritizedSampler

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sampler = PrioritizedSampler(cap, alpha=0.6, beta=0.4)
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), sampler=sampler, batch_size=bs,
                                        priority_key="td_error", generator=gen)
            return rb, "td"
        except RuntimeError:
            from permqn.paper.replay import PERMPrioritySampler

            sampler = PERMPrioritySampler(cap, epsilon=1e-6, td_error_mix=1.0,
                                          importance_weights=replay_cfg.importance_weights)
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), sampler=sampler, batch_size=bs,
                                        priority_key="td_error", generator=gen)
            return rb, "td_fallback"
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cap), batch_size=bs, generator=gen)
    return rb, "uniform"


def transition_priorities(data: TensorDictBase, replay_cfg) -> torch.Tensor:
    """The paper's priority (Eqs 11-12) of every transition of a collected ``[B, T]`` batch.

    ``explored`` = cells covered and ``path_length`` = path so far after the transition,
    ``R_multi`` = :func:`permqn.paper.replay.window_returns` over the next ``replay.n_step`` rewards, cut at
    the episode's end; the last ``n_step - 1`` steps of a batch that did not end get shortened
    windows (the next batch is not waited for: a small, documented bias). Negative priorities are
    clipped to ``replay.epsilon`` by the sampler.

    Returns:
        float ``[B, T]``.
    """
    from permqn.paper.replay import perm_priority, window_returns

    nxt = data["next"]
    shape = data.shape
    rewards = nxt["reward"].reshape(shape).float()
    done = nxt["done"].reshape(shape)
    r_multi = window_returns(rewards, done, replay_cfg.gamma, replay_cfg.n_step)
    return perm_priority(
        nxt["n_visited"].reshape(shape).float(), nxt["path_length"].reshape(shape).float(), r_multi,
        nxt["step_count"].reshape(shape).float(), replay_cfg.time_decay, replay_cfg.epsilon,
    ).float()


def n_step_transitions(data: TensorDictBase, gamma: float, n: int) -> TensorDictBase:
    """n-step transitions (Sutton, 1988) of a collected ``[B, T]`` batch, for the TD(0) estimator.

    For step ``t`` the window is ``k = min(n, steps to the episode's end, T - t)`` steps long:
    ``reward = sum_{i<k} gamma**i r_{t+i}``; ``next`` (observation, done, terminated) is that of
    step ``t + k - 1``; ``steps_to_next_obs = k``, which DQNLoss's TD(0) estimator turns into the
    bootstrap discount ``gamma**k``. Windows are cut at the batch's end (the next batch is not
    waited for; a shorter window is still a valid target). We do not use torchrl's ``MultiStep``:
    it keeps the *first* step's done flags, so a window that runs into a terminal step bootstraps
    from the terminal observation.

    Args:
        data: ``[B, T]`` with ``("next", "reward" | "done" | "terminated" | "observation")``.
        gamma: the DQN discount.
        n: window length (1 returns ``data`` unchanged).

    Returns:
        A new ``[B, T]`` TensorDict with the same keys plus ``steps_to_next_obs`` (``[B, T, 1]``).
    """
    if n <= 1:
        return data
    B, T = data.shape
    nxt = data["next"]
    reward = nxt["reward"].reshape(B, T).float()
    done = nxt["done"].reshape(B, T)
    t = torch.arange(T)
    summed = torch.zeros(B, T)
    k = torch.zeros(B, T, dtype=torch.long)
    alive = torch.ones(B, T, dtype=torch.bool)  # window still open before adding step t + i
    for i in range(n):
        idx = (t + i).clamp_max(T - 1)
        ok = alive & (t + i < T)
        summed = summed + ok * (gamma ** i) * reward[:, idx]
        k = k + ok.long()
        alive = ok & ~done[:, idx]
    last = (t.expand(B, T) + k - 1)  # the step whose next state closes the window
    out = data.clone(False)
    out_next = out["next"]
    for key in ("observation", "done", "terminated"):
        v = nxt[key]
        gather_idx = last.reshape(B, T, *([1] * (v.ndim - 2))).expand_as(v)
        out_next.set(key, v.gather(1, gather_idx))
    out_next.set("reward", summed.reshape(nxt["reward"].shape).to(nxt["reward"].dtype))
    out.set("steps_to_next_obs", k.reshape(B, T, 1))
    return out


def transitions(data: TensorDictBase, replay_cfg, kind: str, n_step: int = 1, gamma: float = 0.99) -> TensorDictBase:
    """The ``[B * T]`` transitions to store (only the keys the loss needs, plus priority); with
    ``n_step > 1`` as :func:`n_step_transitions` (``dqn.n_step``, ``dqn.gamma``)."""
    flat = data.select(*TRANSITION_KEYS)
    if n_step > 1:
        flat = n_step_transitions(flat, gamma, n_step)
    if kind == "perm":
        flat.set("priority", transition_priorities(data, replay_cfg))
    elif kind == "td_fallback":
        flat.set("priority", torch.full(data.shape, TD_FALLBACK_BASE))
    return flat.reshape(-1)


def update_priorities(rb, kind: str, batch: TensorDictBase, replay_cfg) -> None:
    """Write the sampled ``batch``'s new priorities back after a gradient step (its ``td_error``,
    written by the loss): torchrl's ``PrioritizedSampler`` (``td``) reads them off the batch, the
    :class:`permqn.paper.replay.PERMPrioritySampler` gets them with ``td_fallback`` and with ``perm``
    when ``replay.td_error_mix > 0``; other buffers keep theirs."""
    if kind == "td":
        rb.update_tensordict_priority(batch)
    elif kind == "td_fallback" or (kind == "perm" and replay_cfg.td_error_mix > 0):
        rb.update_priority(batch["index"], batch["td_error"].detach().reshape(-1).cpu())
