"""Matplotlib pictures of a coverage run: the map, the robot's path and the base."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402


def coverage_image(obstacle: np.ndarray, visited: np.ndarray) -> np.ndarray:
    """An RGB uint8 image ``[H, W, 3]``: obstacles black, visited green, unvisited free white."""
    img = np.full(obstacle.shape + (3,), 255, dtype=np.uint8)
    img[obstacle] = (30, 30, 30)
    img[visited & ~obstacle] = (90, 180, 90)
    return img


def plot_path(env, paths: torch.Tensor, episode: int = 0, steps: int | None = None, title: str = ""):
    """Figure of episode ``episode`` of a batched run: true map, visited cells, path and base.

    Args:
        env: the :class:`~permqn.envs.CoverageEnv` the run used (after the run).
        paths: positions ``[T + 1, B, 2]`` recorded by :func:`permqn.evaluation.run_episodes`.
        episode: which env of the batch to draw.
        steps: the episode's length (the batch keeps stepping until its last episode ends, so
            the recorded path is cut here); ``None`` = the whole recording.
        title: figure title.
    """
    obstacle = env.true_map[episode].cpu().numpy()
    path = paths[:, episode].cpu().numpy()
    if steps is not None:
        path = path[: int(steps) + 1]
    steps = len(path) - 1
    visited = np.zeros_like(obstacle)
    visited[path[:, 0], path[:, 1]] = True
    H, W = obstacle.shape
    fig, ax = plt.subplots(figsize=(6, 6 * H / max(W, 1) + 0.4), dpi=100)
    ax.imshow(coverage_image(obstacle, visited), interpolation="nearest")
    ax.plot(path[:, 1], path[:, 0], color="tab:blue", linewidth=0.8, alpha=0.8)
    base = env.base[episode].cpu().numpy()
    ax.scatter([base[1]], [base[0]], marker="*", s=160, color="gold", edgecolor="black", zorder=3, label="base")
    ax.scatter([path[-1, 1]], [path[-1, 0]], marker="D", s=50, color="tab:red", zorder=3, label="end")
    ax.set_title(title or f"{steps} steps")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig
