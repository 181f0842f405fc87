"""Run logging: TensorBoard through torchrl's ``TensorboardLogger``, CleanRL-style metric names.

Scalars use the prefixes ``train/`` (per-episode training metrics, reward parts, loss, epsilon,
buffer and memory sizes, recalls), ``eval/`` (greedy evaluations) and ``time/`` (throughput).
Images (the covered map) go to ``images/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional

import numpy as np
import torch
from torchrl.record.loggers import TensorboardLogger


class RunLogger:
    """A thin wrapper that is a no-op when TensorBoard is switched off.

    Args:
        run_dir: the run directory; events go to ``run_dir/tensorboard``.
        name: experiment name.
        enabled: write events at all.
    """

    def __init__(self, run_dir: Path, name: str, enabled: bool = True):
        self.logger: Optional[TensorboardLogger] = None
        if enabled:
            self.logger = TensorboardLogger(exp_name=name, log_dir=str(Path(run_dir) / "tensorboard"))

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        """Log each finite number of ``values`` (``None`` skipped) at ``step``."""
        if self.logger is None:
            return
        for key, value in values.items():
            if value is None:
                continue
            value = float(value)
            if np.isfinite(value):
                self.logger.log_scalar(key, value, step=step)

    def image(self, tag: str, image: np.ndarray, step: int) -> None:
        """Log an RGB uint8 image ``[H, W, 3]`` (upscaled so small maps are visible)."""
        if self.logger is None:
            return
        scale = max(1, 256 // max(image.shape[:2]))
        image = np.kron(image, np.ones((scale, scale, 1), dtype=np.uint8))
        self.logger.experiment.add_image(tag, torch.as_tensor(image).permute(2, 0, 1), global_step=step)

    def hparams(self, flat: Mapping[str, object]) -> None:
        """Record the run's (flattened) config as text, readable in TensorBoard's text tab."""
        if self.logger is None:
            return
        text = "\n".join(f"    {k}: {v}" for k, v in flat.items())
        self.logger.experiment.add_text("config", text, global_step=0)

    def close(self) -> None:
        if self.logger is not None:
            self.logger.experiment.flush()
            self.logger.experiment.close()


def flatten(d: Mapping, prefix: str = "") -> dict:
    """``{"a": {"b": 1}} -> {"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out
