"""Pictures of a coverage run: the map, the robot's path and the base (PNG), and an animation of
an episode (GIF: the known map growing, the path drawn).

Both are cropped to the coverable area (the free component of the base) plus a margin of one
cell: a ROS map is mostly unknown border, which would shrink the part worth seeing to a speck.
"""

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


def crop_box(coverable: np.ndarray, margin: int = 1) -> tuple[slice, slice]:
    """Rows and columns of the bounding box of ``coverable`` grown by ``margin`` cells."""
    rows, cols = np.nonzero(coverable)
    if len(rows) == 0:
        return slice(None), slice(None)
    H, W = coverable.shape
    return (slice(max(rows.min() - margin, 0), min(rows.max() + margin + 1, H)),
            slice(max(cols.min() - margin, 0), min(cols.max() + margin + 1, W)))


#: Colours of the known-map codes (permqn.envs.coverage: unknown, free, obstacle, visited) in animations.
KNOWN_COLOURS = np.array([(150, 150, 150), (235, 235, 235), (30, 30, 30), (140, 200, 140)], dtype=np.uint8)


def known_frame(known: np.ndarray, path: np.ndarray, box: tuple[slice, slice], scale: int) -> np.ndarray:
    """One animation frame: the known map ``[H, W]`` (codes), the path so far ``[t + 1, 2]`` in
    blue and the robot in red, cropped to ``box`` and scaled up ``scale`` times (RGB uint8)."""
    img = KNOWN_COLOURS[np.clip(known, 0, 3)]
    img[path[:, 0], path[:, 1]] = (60, 110, 220)
    img[path[-1, 0], path[-1, 1]] = (220, 40, 40)
    img = img[box]
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)


def animation_frames(known_maps: list, path: np.ndarray, coverable: np.ndarray,
                     max_frames: int = 300, target_px: int = 360) -> list:
    """Frames of an episode's GIF from its known maps per step (``known_maps[t]``: ``[H, W]`` codes
    after ``t`` steps) and its positions ``[T + 1, 2]``; at most ``max_frames`` (evenly spaced,
    the last one kept)."""
    box = crop_box(coverable)
    h = len(range(*box[0].indices(coverable.shape[0])))
    w = len(range(*box[1].indices(coverable.shape[1])))
    scale = max(1, target_px // max(h, w, 1))
    T = min(len(known_maps), len(path))
    idx = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    return [known_frame(known_maps[t], path[: t + 1], box, scale) for t in idx]


def robot_colours(robots: int) -> np.ndarray:
    """``[K, 3]`` uint8: one distinct colour per robot of a team (matplotlib's ``tab10``, then ``hsv``)."""
    cmap = plt.get_cmap("tab10" if robots <= 10 else "hsv")
    picks = range(robots) if robots <= 10 else np.linspace(0, 1, robots, endpoint=False)
    return np.array([[int(255 * c) for c in cmap(x)[:3]] for x in picks], dtype=np.uint8)


def team_frame(known: np.ndarray, paths: np.ndarray, box: tuple[slice, slice], scale: int,
               colours: np.ndarray) -> np.ndarray:
    """One frame of a team's episode: the known map ``[H, W]``, each robot's path so far
    (``paths`` ``[t + 1, K, 2]``) in a light shade of its colour and the robot in its colour with a
    black centre, cropped to ``box`` and scaled ``scale`` times (RGB uint8)."""
    img = KNOWN_COLOURS[np.clip(known, 0, 3)].copy()
    light = (colours.astype(np.int32) + 2 * 255) // 3
    for k in range(paths.shape[1]):
        img[paths[:, k, 0], paths[:, k, 1]] = light[k]
    img = img[box]
    img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    r0, c0 = box[0].start or 0, box[1].start or 0
    for k in range(paths.shape[1]):
        r, c = (paths[-1, k, 0] - r0) * scale, (paths[-1, k, 1] - c0) * scale
        img[r: r + scale, c: c + scale] = colours[k]
        if scale >= 3:
            m = scale // 3
            img[r + m: r + scale - m, c + m: c + scale - m] = 0
    return img


def team_animation_frames(known_maps: list, paths: np.ndarray, coverable: np.ndarray, max_frames: int = 300,
                          target_px: int = 360) -> list:
    """Frames of a team episode's GIF: the known maps per step (``[H, W]`` codes after ``t`` steps)
    and the robots' positions ``[T + 1, K, 2]``, one colour per robot (:func:`robot_colours`); at most
    ``max_frames`` (evenly spaced, the last one kept)."""
    box = crop_box(coverable)
    h = len(range(*box[0].indices(coverable.shape[0])))
    w = len(range(*box[1].indices(coverable.shape[1])))
    scale = max(1, target_px // max(h, w, 1))
    colours = robot_colours(paths.shape[1])
    T = min(len(known_maps), len(paths))
    idx = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    return [team_frame(known_maps[t], paths[: t + 1], box, scale, colours) for t in idx]


def save_gif(frames: list, path, duration_ms: int = 60) -> None:
    """Write RGB frames as a looping GIF (Pillow), atomically."""
    from PIL import Image

    from permqn.common.checkpoint import atomic_write

    images = [Image.fromarray(f) for f in frames]
    atomic_write(path, lambda f: images[0].save(f, format="GIF", save_all=True, append_images=images[1:],
                                                 duration=duration_ms, loop=0), binary=True)


def plot_path(env, paths: torch.Tensor, episode: int = 0, steps: int | None = None, title: str = ""):
    """Figure of episode ``episode`` of a batched run: true map, visited cells, path and base,
    cropped to the coverable area (:func:`crop_box`).

    Args:
        env: the :class:`~permqn.envs.coverage.CoverageEnv` the run used (after the run).
        paths: positions ``[T + 1, B, 2]`` recorded by :func:`permqn.evaluation.episodes.run_episodes`.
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
    rows, cols = crop_box(env.coverable[episode].cpu().numpy())
    h, w = len(range(*rows.indices(H))), len(range(*cols.indices(W)))
    fig, ax = plt.subplots(figsize=(6, 6 * h / max(w, 1) + 0.4), dpi=100)
    ax.imshow(coverage_image(obstacle, visited), interpolation="nearest")
    ax.plot(path[:, 1], path[:, 0], color="tab:blue", linewidth=0.8, alpha=0.8)
    base = env.base[episode].cpu().numpy()
    ax.scatter([base[1]], [base[0]], marker="*", s=160, color="gold", edgecolor="black", zorder=3, label="base")
    ax.scatter([path[-1, 1]], [path[-1, 0]], marker="D", s=50, color="tab:red", zorder=3, label="end")
    # imshow's cell centres are integers: the box edges sit half a cell outside them
    r0, r1, _ = rows.indices(H)
    c0, c1, _ = cols.indices(W)
    ax.set_xlim(c0 - 0.5, c1 - 0.5)
    ax.set_ylim(r1 - 0.5, r0 - 0.5)
    ax.set_title(title or f"{steps} steps")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def budget_curves(res: dict, budgets, labels, path, metrics=("returned", "coverage"), title: str = "{}") -> None:
    """The Fig. 3 studies' picture: per metric, mean +- std over seeds against the budget, one line
    per label. ``res[(budget, label)]`` is a list of per-seed dicts; ``title`` formats the metric."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4))
    for label in labels:
        for ax, c in zip(axes, metrics):
            m = [np.mean([r[c] for r in res[(b, label)]]) for b in budgets]
            s = [np.std([r[c] for r in res[(b, label)]]) for b in budgets]
            ax.errorbar(budgets, m, yerr=s, marker="o", capsize=3, label=label)
            ax.set_xlabel("budget x n_free")
            ax.set_title(title.format(c))
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
