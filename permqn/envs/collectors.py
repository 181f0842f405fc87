"""Collection backends: where the env steps run while the learner trains (config ``collector``).

:func:`make_collector` builds a torchrl collector for ``backend``:

* ``direct`` -- torchrl's ``Collector`` in the learner's process (one batched env).
* ``multi`` -- torchrl's multi-process collector (``Collector(..., backend="process")``, a
  ``MultiSyncCollector``): ``workers`` processes on this machine, each stepping its own batched env.
* ``ray`` -- torchrl's ``RayCollector`` (``Collector(..., backend="ray")``): ``workers`` Ray actors,
  on this machine or on a Ray cluster (``RAY_ADDRESS``, or an already initialised ``ray``). Ray is
  the optional extra ``permqn[ray]``.

Both parallel backends are synchronous: each yielded batch holds one sub-batch of every worker, so
the rows of :func:`as_rows`'s ``[workers * B, T]`` view always belong to the same robots, and the
learner's per-robot episode bookkeeping is the same as with ``direct``. Policy weights (and the
buffers, e.g. the exploration epsilon) are sent with ``collector.update_policy_weights_()``.

The trajectory memory (docs/spec.md#memory) is a Python object, not a tensor, so weight updates cannot
carry it. In a worker, :class:`WorkerMemoryRecall` gives the recall module the worker's own memory
and :class:`EpisodeRecorder` (a transform on the worker's env) feeds it with the episodes that worker
finishes: every worker recalls from its own episodes. The learner's memory (checkpointed, used by the
greedy evaluation) is still fed from every batch that comes back, and the ``recalled`` key of the
batch carries the recall counts back.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Callable, Optional, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, Transform, TransformedEnv

from permqn.common.errors import InputError

BACKENDS = ("direct", "multi", "ray")
#: ``total_frames`` of an endless Ray collector (see :func:`make_collector`).
ENDLESS = 2**62

#: The one-line hint of a missing Ray.
RAY_HINT = "backend 'ray' needs Ray: pip install 'permqn[ray]' (or pip install ray)"

#: Trajectory memories of this process, by key: in a worker, the recall module and the episode
#: recorder of the env find the same memory here.
_PROCESS_MEMORIES: dict = {}


def require_ray():
    """Import Ray, or raise the one-line :class:`InputError` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise InputError("collector.backend", RAY_HINT) from None
    return ray


def make_collector(
    backend: str,
    env_fns: Sequence[Callable[[], EnvBase]] | EnvBase,
    policy: Callable,
    *,
    frames_per_batch: int,
    device: Any = "cpu",
    worker_cpus: float = 1.0,
):
    """A torchrl collector of the chosen backend, endless (``total_frames = -1``).

    Args:
        backend: ``direct``, ``multi`` or ``ray``.
        env_fns: ``direct``: the env itself (or one constructor); ``multi`` / ``ray``: one picklable
            constructor per worker (their number is the number of workers).
        policy: the collection policy (a tensordict module).
        frames_per_batch: frames of one yielded batch, all workers together; each worker collects
            ``frames_per_batch / workers`` of them.
        device: where the env and the policy run.
        worker_cpus: Ray: CPUs reserved per worker actor.

    Returns:
        The collector; iterate it, and view each batch with :func:`as_rows`.
    """
    from torchrl.collectors import Collector

    if backend not in BACKENDS:
        raise InputError("collector.backend", f"{backend!r} is not one of {list(BACKENDS)}")
    common = dict(total_frames=-1, device=device, auto_register_policy_transforms=False)
    if backend == "direct":
        env = env_fns if isinstance(env_fns, EnvBase) else (env_fns[0]() if len(env_fns) == 1 else None)
        if env is None:
            raise InputError("collector.workers", "backend 'direct' runs exactly one env (workers: 1)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            return Collector(env, policy, frames_per_batch=frames_per_batch, **common)
    env_fns = list(env_fns)
    workers = len(env_fns)
    if frames_per_batch % workers:
        raise InputError("dqn.frames_per_batch", f"must be a multiple of collector.workers ({workers}), got {frames_per_batch}")
    if backend == "multi":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            return Collector(env_fns, policy, backend="process", num_collectors=workers, sync=True,
                             frames_per_batch=frames_per_batch, **common)
    require_ray()
    from torchrl.collectors.distributed.ray import DEFAULT_RAY_INIT_CONFIG

    options = {
        "remote_configs": {"num_cpus": float(worker_cpus), "num_gpus": None, "memory": None},
        # used only when Ray is not initialised yet: ray.init() joins RAY_ADDRESS's cluster if set,
        # else starts a local one; the workers' logs (a print of each collector) stay in Ray's files
        "ray_init_config": {**DEFAULT_RAY_INIT_CONFIG, "log_to_driver": False},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        # RayCollector's loop runs while collected < total_frames, so "endless" (-1) would yield
        # nothing there: a practically endless count instead
        collector = Collector(env_fns, policy, backend="ray", num_collectors=workers, sync=True,
                              backend_options=options, frames_per_batch=frames_per_batch,
                              total_frames=ENDLESS, device=device)
    # registers the learner's policy as the source of later update_policy_weights_() calls
    collector.update_policy_weights_(policy)
    return collector


def as_rows(data: TensorDictBase) -> TensorDictBase:
    """A collected batch as ``[robots, T]``: the Ray collector stacks its workers' ``[B, T]``
    batches to ``[workers, B, T]``, the multi-process one concatenates them to ``[workers * B, T]``."""
    if data.ndim > 2:
        data = data.reshape(-1, data.shape[-1])
    return data


# ----------------------------------------------------------------------------------------------
# The trajectory memory inside a worker
# ----------------------------------------------------------------------------------------------


def process_memory(key: str, default: Callable[[], Any]) -> Any:
    """This process's trajectory memory under ``key`` (made with ``default()`` on first use)."""
    if key not in _PROCESS_MEMORIES:
        _PROCESS_MEMORIES[key] = default()
    return _PROCESS_MEMORIES[key]


class WorkerMemoryRecall(TensorDictModuleBase):
    """A :class:`permqn.paper.memory.MemoryRecallModule` that, once it runs in another process than the
    one that built it (a collector worker), recalls from that process's memory (:func:`process_memory`
    under ``key``; it starts as a copy of the memory the module was sent with), the one the worker
    env's :class:`EpisodeRecorder` fills. In the building process it is the plain module."""

    def __init__(self, recall: TensorDictModuleBase, key: str):
        super().__init__()
        self.recall = recall
        self.key = str(key)
        self.in_keys, self.out_keys = list(recall.in_keys), list(recall.out_keys)
        self._pid = os.getpid()

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if os.getpid() != self._pid:
            self.recall.memory = process_memory(self.key, lambda: self.recall.memory)
            self._pid = os.getpid()
        return self.recall(td)


class EpisodeRecorder(Transform):
    """Env transform of a collector worker: feeds the episodes this env finishes to the worker's
    trajectory memory (:func:`process_memory` under ``key``).

    Steps are buffered and handed to ``make_recorder(memory)`` (an object with ``feed(data)`` over
    ``[B, T]`` batches, as the learner's recorder) whenever an episode ends, or after ``chunk``
    steps (ours, 64: one stack per chunk instead of per-step bookkeeping), so a finished
    trajectory is recallable from the next step on.

    Args:
        key: the memory's key.
        make_memory: builds the memory if the policy has not registered one yet.
        make_recorder: ``memory -> recorder``.
        chunk: steps buffered per feed.
    """

    STEP_KEYS = ("state", "position", "action")
    NEXT_KEYS = ("done", "state", "position", "coverage", "energy_used", "path_length", "observation")

    def __init__(self, key: str, make_memory: Callable[[], Any], make_recorder: Callable[[Any], Any],
                 chunk: int = 64):
        super().__init__(in_keys=[], out_keys=[])
        self.key, self.make_memory, self.make_recorder = str(key), make_memory, make_recorder
        self.chunk = int(chunk)
        self._steps: list = []
        self._recorder = None

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        step = tensordict.select(*self.STEP_KEYS).clone()
        step.set("next", next_tensordict.select(*self.NEXT_KEYS).clone())
        self._steps.append(step)
        if len(self._steps) >= self.chunk or bool(next_tensordict.get("done").any()):
            self.flush()
        return next_tensordict

    def flush(self) -> None:
        """Feed the buffered steps to the memory."""
        if not self._steps:
            return
        if self._recorder is None:
            self._recorder = self.make_recorder(process_memory(self.key, self.make_memory))
        data = torch.stack(self._steps, dim=-1)
        if data.ndim == 1:
            data = data.unsqueeze(0)
        self._steps = []
        self._recorder.feed(data)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def with_recorder(env: EnvBase, recorder: Optional[EpisodeRecorder]) -> EnvBase:
    """``env`` with ``recorder`` appended (or ``env`` itself when ``recorder`` is None)."""
    return env if recorder is None else TransformedEnv(env, recorder)
