"""Learning curves of DQN runs, read off their TensorBoard events."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def figure_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return img


def read_scalars(run_dir: str | Path) -> dict:
    """All scalars of a run's TensorBoard events: ``{tag: (steps, values)}`` (numpy arrays)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict = {}
    for events in sorted(Path(run_dir, "tensorboard").rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            ev = acc.Scalars(tag)
            steps, vals = out.get(tag, (np.zeros(0), np.zeros(0)))
            out[tag] = (np.concatenate([steps, [e.step for e in ev]]), np.concatenate([vals, [e.value for e in ev]]))
    return out


def plot_learning_curve(run_dir: str | Path, out_png: str | Path) -> None:
    """Plot a run's learning curve (training episodes' coverage and steps_ratio, smoothed, the
    greedy evaluations and, with ``train.keep_best``, the kept one) from its TensorBoard events
    (and ``best.json``) to ``out_png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = read_scalars(run_dir)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=110)
    for ax, key in zip(axes[:2], ("coverage", "steps_ratio")):
        if f"train/{key}" in s:
            x, y = s[f"train/{key}"]
            order = np.argsort(x, kind="stable")
            x, y = x[order], y[order]
            k = max(1, len(y) // 20)
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x, y, ".", alpha=0.25, color="tab:blue", label="training episodes")
            ax.plot(x[k - 1:], smooth, color="tab:blue", label=f"running mean ({k})")
        if f"eval/{key}" in s:
            x, y = s[f"eval/{key}"]
            ax.plot(x, y, "o-", color="tab:red", label="greedy eval (held-out maps)")
        best = Path(run_dir, "best.json")
        if best.is_file():
            import json

            b = json.loads(best.read_text())
            if b["aggregate"].get(key) is not None:
                ax.plot([b["frames"]], [b["aggregate"][key]], "*", ms=14, color="gold", mec="k",
                        label="best.pt (keep_best)")
        ax.set_xlabel("env frames")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if "train/loss" in s:
        x, y = s["train/loss"]
        axes[2].semilogy(x, y, color="tab:green")
        axes[2].set_title("TD loss")
        axes[2].set_xlabel("env frames")
        axes[2].grid(alpha=0.3)
    fig.suptitle(f"DQN learning curve: {Path(run_dir).name}")
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)


def plot_eval_curves(runs: dict, out_png: str | Path, title: str = "held-out greedy evaluations") -> None:
    """Held-out ``eval/steps_ratio`` and ``eval/coverage`` over env frames of several runs
    (``{label: run_dir}``) in one figure, for comparing training recipes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=110)
    for label, run_dir in runs.items():
        s = read_scalars(run_dir)
        for ax, key in zip(axes, ("steps_ratio", "coverage")):
            if f"eval/{key}" in s:
                x, y = s[f"eval/{key}"]
                order = np.argsort(x, kind="stable")
                ax.plot(x[order], y[order], "o-", ms=3, label=label)
    for ax, key in zip(axes, ("steps_ratio (lower is better)", "coverage")):
        ax.set_xlabel("env frames")
        ax.set_title(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
