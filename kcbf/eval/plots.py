"""Figures: the path with obstacles and the predicted backup trajectories."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kcbf._io import atomic_write  # noqa: E402
from kcbf.safety.barriers import CircleObstacle, GroundParaboloid  # noqa: E402
from kcbf.sim.closed_loop import Rollout  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

    from kcbf.sim.multi_agent import SwarmRollout


def plot_path(
    roll: Rollout,
    obstacles: list[CircleObstacle],
    start: ArrayLike | None = None,
    goal: ArrayLike | None = None,
    every: int = 5,
    title: str = "",
    position: Sequence[int] = (0, 1),
) -> Figure:
    """The path of the true state, the obstacles, and every `every`-th predicted backup trajectory with the
    error bound at its end.

    Args:
        roll: a single-agent episode.
        obstacles: the obstacles.
        start: the start position, marked (or None).
        goal: the goal position, marked (or None).
        every: draw every this many steps' prediction.
        title: the axes' title.
        position: the position coordinates of the state.

    Returns:
        The matplotlib figure.
    """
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
        ax.scatter(
            roll.x[:-1][fb, 0, px],
            roll.x[:-1][fb, 0, py],
            s=12,
            color="tab:orange",
            zorder=5,
            label="backup applied",
        )
    if start is not None:
        ax.scatter([start[0]], [start[1]], marker="o", color="k", zorder=6, label="start")
    if goal is not None:
        ax.scatter(
            [goal[0]], [goal[1]], marker="*", s=150, color="gold", edgecolor="k", zorder=6, label="goal"
        )
    ax.plot([], [], color="tab:gray", lw=0.7, label="predicted backup (Koopman)")
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


# ---- multi-agent (paper V.B, Fig. 1 (b), (c)) ------------------------------------------------------------
def _swarm_axes(ax, roll, obstacles, position=(0, 1), pad: float = 0.15):
    px, py = position
    for o in obstacles:
        ax.add_patch(plt.Circle((o.cx, o.cy), o.r, color="tab:red", alpha=0.35, lw=0))
        ax.add_patch(plt.Circle((o.cx, o.cy), o.r, color="tab:red", fill=False, lw=1))
    p = roll.x_fine[..., [px, py]]
    lo, hi = p.reshape(-1, 2).min(axis=0) - pad, p.reshape(-1, 2).max(axis=0) + pad
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.grid(alpha=0.3)


def plot_swarm(
    roll: SwarmRollout,
    obstacles: list[CircleObstacle],
    d_min: float = 0.16,
    title: str = "",
    position: Sequence[int] = (0, 1),
    ax: Axes | None = None,
) -> Figure:
    """The paths of all robots (true states), start (circle) and goal (star) markers, obstacles, and the
    robots' footprints (radius d_min / 2) at the moment of the closest approach between two of them; black
    dots where a robot applied its backup.

    Args:
        roll: a swarm episode.
        obstacles: the obstacles.
        d_min: the robot-robot distance to keep (footprints of radius d_min / 2).
        title: the axes' title.
        position: the position coordinates of the state.
        ax: draw into these axes (None: a new figure).

    Returns:
        The figure.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 6.6))
    else:
        fig = ax.figure
    px, py = position
    _swarm_axes(ax, roll, obstacles, position)
    N = roll.x.shape[1]
    colors = plt.cm.tab10(np.arange(N) % 10)
    for i in range(N):
        ax.plot(roll.x_fine[:, i, px], roll.x_fine[:, i, py], color=colors[i], lw=1.6)
        fb = roll.fallback[:, i]
        if fb.any():
            ax.scatter(roll.x[:-1][fb, i, px], roll.x[:-1][fb, i, py], s=8, color="k", zorder=5)
    if roll.starts is not None:
        ax.scatter(
            roll.starts[:, px],
            roll.starts[:, py],
            marker="o",
            s=50,
            c=colors,
            edgecolor="k",
            zorder=6,
            label="start / return",
        )
    if roll.goals is not None:
        ax.scatter(
            roll.goals[:, 0],
            roll.goals[:, 1],
            marker="*",
            s=160,
            c=colors,
            edgecolor="k",
            zorder=6,
            label="goal",
        )
    if N > 1:
        p = roll.x[:, :, [px, py]]
        D = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
        D[:, np.arange(N), np.arange(N)] = np.inf
        k = int(np.argmin(D.min(axis=(1, 2))))
        for i in range(N):
            ax.add_patch(plt.Circle(tuple(p[k, i]), d_min / 2, color=colors[i], fill=False, lw=0.8, ls="--"))
        ax.plot(
            [],
            [],
            color="k",
            lw=0.8,
            ls="--",
            label=f"footprints at closest approach (t = {roll.t[k]:.1f} s)",
        )
    if roll.fallback.any():
        ax.scatter([], [], s=8, color="k", label="backup applied")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=7, frameon=False)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def animate_swarm(
    roll: SwarmRollout,
    obstacles: list[CircleObstacle],
    path: str | os.PathLike,
    d_min: float = 0.16,
    every: int = 3,
    fps: int = 10,
    trail: int = 60,
    title: str = "",
    position: Sequence[int] = (0, 1),
    dpi: int = 70,
) -> None:
    """GIF of the episode: robots as discs of radius d_min / 2, their recent trails, and the Koopman-predicted
    backup trajectories each robot's filter used at that step (orange where it applied the backup; needs
    `roll.predictions`). The static background is drawn once and the moving artists blitted onto it; the
    frames are written with Pillow (which comes with matplotlib).

    Args:
        roll: a swarm episode with its predictions (`record_predictions=True`).
        obstacles: the obstacles.
        path: the GIF to write.
        d_min: the robot-robot distance to keep (discs of radius d_min / 2).
        every: one frame every this many control steps.
        fps: frames per second.
        trail: control steps of trail behind each robot.
        title: the figure's title.
        position: the position coordinates of the state.
        dpi: the frames' resolution.
    """
    from PIL import Image

    px, py = position
    N = roll.x.shape[1]
    colors = plt.cm.tab10(np.arange(N) % 10)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=dpi)
    _swarm_axes(ax, roll, obstacles, position)
    if roll.goals is not None:
        ax.scatter(roll.goals[:, 0], roll.goals[:, 1], marker="*", s=80, c=colors, edgecolor="k", zorder=3)
    ax.set_title(" ", fontsize=9)
    fig.tight_layout()
    discs = [
        ax.add_patch(plt.Circle((0, 0), d_min / 2, color=colors[i], alpha=0.6, zorder=4, animated=True))
        for i in range(N)
    ]
    trails = [ax.plot([], [], color=colors[i], lw=1.0, animated=True)[0] for i in range(N)]
    preds = [
        ax.plot([], [], color="k", lw=1.3, marker="o", markevery=[-1], ms=2.5, animated=True)[0]
        for _ in range(N)
    ]
    label = ax.text(
        0.5, 1.01, "", transform=ax.transAxes, ha="center", va="bottom", fontsize=9, animated=True
    )
    has_pred = roll.predictions is not None and roll.predictions.shape[0] == roll.u.shape[0]
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for k in range(0, roll.x.shape[0], every):
        canvas.restore_region(background)
        for i in range(N):
            discs[i].center = (roll.x[k, i, px], roll.x[k, i, py])
            lo = max(0, k - trail)
            trails[i].set_data(roll.x[lo : k + 1, i, px], roll.x[lo : k + 1, i, py])
            if has_pred and k < roll.predictions.shape[0]:
                tr = roll.predictions[k, i]
                preds[i].set_data(tr[:, px], tr[:, py])
                preds[i].set_color("tab:orange" if roll.fallback[k, i] else "k")
        label.set_text(f"{title}  t = {roll.t[k]:.1f} s")
        for artist in (*trails, *discs, *preds, label):  # the predicted backups on top
            ax.draw_artist(artist)
        rgb = np.asarray(canvas.buffer_rgba())[..., :3]
        images.append(Image.fromarray(rgb.copy()).quantize(colors=64, method=Image.Quantize.MEDIANCUT))
    plt.close(fig)
    atomic_write(
        path,
        lambda fh: images[0].save(
            fh,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / fps),
            loop=0,
            optimize=False,
        ),
    )


def plot_min_distance_histogram(min_dist: np.ndarray, d_min: float, title: str = "") -> Figure:
    """Monte Carlo: the histogram of the per-episode minimum pairwise distance, with d_min marked.

    Args:
        min_dist: (E,) per-episode minimum distances (m).
        d_min: the distance to keep (m).
        title: the axes' title.

    Returns:
        The figure.
    """
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(np.asarray(min_dist), bins=20, color="tab:blue", alpha=0.8)
    ax.axvline(d_min, color="tab:red", lw=1.5, label=f"d_min = {d_min:g} m (collision below)")
    ax.set_xlabel("minimum robot-robot distance in the episode [m]")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_landing(
    rolls: dict, ground: GroundParaboloid | Mapping | None, land_altitude: float = 0.05
) -> Figure:
    """Fig. 2 of the paper: per variant (columns) altitude and vertical speed vs time of every quadrotor
    (until it lands), and its 3-D path with the ground paraboloid.

    Args:
        rolls: {variant: LandingRollout}.
        ground: a `GroundParaboloid` or a mapping {z0, curvature}; None draws none.
        land_altitude: the landing altitude, marked (m).

    Returns:
        The figure.
    """
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3-D projection)

    ground = GroundParaboloid.from_config(ground)
    names = {
        1: "(1) collision CBF only",
        2: "(2) + ground CBF, nominal model",
        3: "(3) + ground CBF, Koopman with ground effect",
    }
    cols = sorted(rolls)
    fig = plt.figure(figsize=(4.6 * len(cols), 10))
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for c, v in enumerate(cols):
        r = rolls[v]
        axz = fig.add_subplot(3, len(cols), 1 + c)
        axv = fig.add_subplot(3, len(cols), 1 + len(cols) + c, sharex=axz)
        ax3 = fig.add_subplot(3, len(cols), 1 + 2 * len(cols) + c, projection="3d")
        for i in range(r.x.shape[1]):
            a = np.r_[r.active[:, i], False]
            a[1:] |= r.active[:, i]  # include the touchdown sample
            col = colors[i % len(colors)]
            axz.plot(r.t[a], r.x[a, i, 2], color=col, lw=1.2, label=f"quad {i + 1}")
            axv.plot(r.t[a], r.x[a, i, 8], color=col, lw=1.2)
            ax3.plot(r.x[a, i, 0], r.x[a, i, 1], r.x[a, i, 2], color=col, lw=1.2)
            if r.landed[i]:
                axv.annotate(f"{r.impact_vz[i]:.2f}", (r.t_land[i], r.impact_vz[i]), fontsize=7, color=col)
        axz.axhline(land_altitude, color="k", lw=0.6, ls="--")
        axz.set_yscale("log")
        axz.set_ylim(0.03, 3)
        axz.set_title(names.get(v, str(v)), fontsize=10)
        axz.set_ylabel("altitude z (m)")
        axv.axhline(-0.3, color="tab:red", lw=0.6, ls=":")
        axv.set_ylabel("vertical speed v_z (m/s)")
        axv.set_xlabel("time (s)")
        if c == 0:
            axz.legend(fontsize=8)
        if ground is not None:  # its zero set z = z0 + curvature r^2
            rr, th = np.meshgrid(np.linspace(0, 0.3, 8), np.linspace(0, 2 * np.pi, 24))
            ax3.plot_surface(
                rr * np.cos(th),
                rr * np.sin(th),
                ground.z0 + ground.curvature * rr**2,
                alpha=0.15,
                color="gray",
                lw=0,
            )
        ax3.set_xlabel("x")
        ax3.set_ylabel("y")
        ax3.set_zlabel("z")
    fig.tight_layout()
    return fig
