"""Shared helpers of the benchmarks: machine description and timing."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable

# The benchmarks run as scripts (``python bench/NAME.py``): make the repository root importable so
# ``bench.*`` and an un-installed ``permqn`` resolve.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_info() -> dict:
    """What a reader needs to compare two benchmark runs: CPU, cores, library versions, threads, GPU."""
    import numpy as np
    import torch

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {
        "cpu": cpu_model(),
        "cores": f"{os.cpu_count()} logical, {usable} usable",
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch threads": torch.get_num_threads(),
        "numpy": np.__version__,
    }
    try:
        import torchrl

        info["torchrl"] = torchrl.__version__
    except ImportError:
        pass
    try:
        import numba

        from permqn.world import kernels

        info["numba"] = f"{numba.__version__} (fused CPU kernels {'on' if kernels.AVAILABLE else 'off: PERMQN_FUSED=0'})"
    except ImportError:
        info["numba"] = "not installed (fused CPU kernels off)"
    if torch.cuda.is_available():
        info["cuda"] = f"{torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda})"
    else:
        info["cuda"] = "not available"
    return info


def format_info(info: dict) -> str:
    width = max(len(k) for k in info)
    return "\n".join(f"{k:<{width}} : {v}" for k, v in info.items())


def timed(fn: Callable[[], None], sync: Callable[[], None] = lambda: None) -> float:
    """Wall seconds of ``fn()`` (after ``sync()`` both before and after, for asynchronous devices)."""
    sync()
    t0 = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - t0


def table(rows: list[list], header: list[str]) -> str:
    """A plain fixed-width text table (right-aligned columns)."""
    cells = [[str(h) for h in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
