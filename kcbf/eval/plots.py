"""Figures: the path with obstacles and the predicted backup trajectories."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kcbf.safety.barriers import CircleObstacle  # noqa: E402
from kcbf.sim.closed_loop import Rollout  # noqa: E402


def plot_path(roll: Rollout, obstacles: list[CircleObstacle], start=None, goal=None, every: int = 5,
              title: str = "", position=(0, 1)):
    """Path of the true state, obstacles, and every `every`-th predicted backup trajectory with its
    error-bound tube end. Returns the matplotlib Figure."""
    fig, ax = plt.subplots(figsize=(7, 5))
    px, py = position
    for o in obstacles:
        ax.add_patch(plt.Circle((o.cx, o.cy), o.r, color="tab:red", alpha=0.35, lw=0))
        ax.add_patch(plt.Circle((o.cx, o.cy), o.r, color="tab:red", fill=False, lw=1))
    preds = roll.predictions
    for i in range(0, preds.shape[0], every):
        tr = preds[i, 0]
        ax.plot(tr[:, px], tr[:, py], color="tab:gray", lw=0.7, alpha=0.6)
        e = roll.bounds[i, 0, -1]
        if np.isfinite(e) and e > 0:
            ax.add_patch(plt.Circle((tr[-1, px], tr[-1, py]), e, color="tab:gray", fill=False, lw=0.5))
    ax.plot(roll.x_fine[:, 0, px], roll.x_fine[:, 0, py], color="tab:blue", lw=2, label="true path")
    fb = roll.fallback[:, 0]
    if fb.any():
        ax.scatter(roll.x[:-1][fb, 0, px], roll.x[:-1][fb, 0, py], s=12, color="tab:orange", zorder=5,
                   label="backup applied")
    if start is not None:
        ax.scatter([start[0]], [start[1]], marker="o", color="k", zorder=6, label="start")
    if goal is not None:
        ax.scatter([goal[0]], [goal[1]], marker="*", s=150, color="gold", edgecolor="k", zorder=6, label="goal")
    ax.plot([], [], color="tab:gray", lw=0.7, label="predicted backup (Koopman)")
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig
