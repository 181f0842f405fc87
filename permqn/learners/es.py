"""Evolution strategies on whole episodes: the optimiser of the window scorer and the team weights.

Salimans et al. (2017) with antithetic pairs and common random maps: every generation draws fresh
maps, scores each pair ``x +- sigma * scale * eps`` on the *same* maps (so the maps' randomness
cancels in the pair's difference) and takes an Adam step along the estimated gradient. It needs
only a fitness (an episode figure to minimise), so what it fits is what ``eval.py`` measures.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional

import numpy as np

__all__ = ["evolve"]


def evolve(draw: Callable[[int], Any], x0: np.ndarray, fitness: Callable[[Any, np.ndarray], float], *,
           generations: int, population: int, sigma: float, lr: float, seed: int,
           scales: Optional[np.ndarray] = None, holdout: Any = None, eval_every: int = 10,
           log: Optional[Callable[[int, dict, np.ndarray], None]] = None) -> tuple[np.ndarray, list]:
    """Minimise ``fitness(state, x)`` over ``x`` by ES (antithetic pairs, Adam; ours: the settings
    of the training scripts).

    Every generation ``g`` draws ``state = draw(g)``, scores ``population`` pairs
    ``x +- sigma * scales * eps`` (``eps`` standard normal; ``scales`` per entry, default 1) on it,
    and takes an Adam step of size ``lr`` (in units of ``scales``) along
    ``mean((f+ - f-) eps) / (2 sigma)``. Every ``eval_every`` generations (and the first and last)
    ``x`` is scored on ``holdout`` (fixed maps, never trained on). Returns the final ``x`` and the
    history (one dict per logged generation: ``generation``, ``train``, ``holdout``, ``seconds``);
    ``log`` is called with each and that generation's ``x``.
    """
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64).copy()
    s = np.ones_like(x) if scales is None else np.asarray(scales, dtype=np.float64)
    if s.shape != x.shape:
        raise ValueError(f"scales of shape {s.shape} do not fit x of shape {x.shape}")
    m, v = np.zeros_like(x), np.zeros_like(x)
    b1, b2 = 0.9, 0.999
    history: list = []
    t0 = time.perf_counter()
    for g in range(1, generations + 1):
        state = draw(g)
        eps = rng.standard_normal((population, x.shape[0]))
        fp = np.array([fitness(state, x + sigma * s * e) for e in eps])
        fm = np.array([fitness(state, x - sigma * s * e) for e in eps])
        grad = ((fp - fm)[:, None] * eps).mean(0) / (2 * sigma)
        m = b1 * m + (1 - b1) * grad
        v = b2 * v + (1 - b2) * grad ** 2
        x = x - lr * s * (m / (1 - b1 ** g)) / (np.sqrt(v / (1 - b2 ** g)) + 1e-8)
        if g == 1 or g == generations or g % max(1, eval_every) == 0:
            row = {"generation": g, "train": float((fp.mean() + fm.mean()) / 2),
                   "holdout": float(fitness(holdout, x)) if holdout is not None else math.nan,
                   "seconds": time.perf_counter() - t0}
            history.append(row)
            if log is not None:
                log(g, row, x.copy())
    return x, history


def report(g: int, row: dict, start: float, logger: Any, metric: str) -> None:
    """Print one logged generation of :func:`evolve` and log it to TensorBoard (``train/METRIC``,
    ``eval/METRIC``, ``eval/ratio_to_start``: the held-out figure over ``start``'s, ``time/seconds``);
    adds ``ratio_to_start`` to ``row``."""
    row["ratio_to_start"] = row["holdout"] / start
    print(f"gen {g:4d}  train {row['train']:.4f}  held-out {row['holdout']:.4f} "
          f"({row['ratio_to_start']:.4f}x the start)  {row['seconds']:.0f} s", flush=True)
    logger.scalars({f"train/{metric}": row["train"], f"eval/{metric}": row["holdout"],
                    "eval/ratio_to_start": row["ratio_to_start"], "time/seconds": row["seconds"]}, g)
