"""`SwarmSwap`: N robots on a circle drive through the centre to the far side and back, each supervised by its
own robust Koopman CBF filter, decentralised (paper V.B; conf/scenario/swarm.yaml)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kcbf._io import save_figure, save_npz
from kcbf.config_checks import as_number, require
from kcbf.pipeline.common import scalars
from kcbf.pipeline.plugins import build
from kcbf.pipeline.scenarios.base import Episode, Scenario, certificate_metrics, distribution
from kcbf.safety.barriers import obstacles_from_list


def _positive(key: str, value, allow_none: bool = False):
    if value is None and allow_none:
        return None
    out = as_number(value, key)
    require(out > 0, key, f"must be > 0, got {value}")
    return out


class SwarmSwap(Scenario):
    """N robots on a circle swap places through its centre and come back (paper V.B, ``scenario=swarm``).

    Args:
        n_agents: N.
        radius: the circle's radius (m); layout as in `kcbf.sim.multi_agent.swap_layout`.
        legacy: the legacy controller of each robot (config node, `kcbf.legacy` protocol; built with its
            goal, and its start, the system and return_to_start=True when it takes them).
        center: the circle's centre [X, Y].
        angle0: the first robot's angle on the circle (rad).
        goal_offset: the goals' extra rotation about the centre (rad), or "auto" (`swap_layout`).
        start_noise: {position, heading} perturbation of the starts in eval.py (Monte Carlo:
            mc.start_noise).
        obstacles: [[cx, cy, r], ...] for every robot.
        d_min: robot-robot distance to keep (centre to centre, m).
        duration: episode length (s).
        deadlock_time: an episode without progress for this long ends as a deadlock (s; None: never).
        progress_tol: the distance drop that counts as progress (m) (`run_swarm_episode`).
        animation: eval.py also writes swap.gif.
        name: a label (`Scenario.name`).
        for_system: the system the numbers are written for (`Scenario.for_system`).

    Raises:
        ValueError: an option of the wrong type or range, naming `scenario.<key>`.
    """

    filter_kinds = ("swarm",)
    trains_without_checkpoint = True

    def __init__(
        self,
        n_agents: int,
        radius: float,
        legacy: dict,
        center: Sequence[float] = (0.0, 0.0),
        angle0: float = 0.0,
        goal_offset: float | str = "auto",
        start_noise: dict | None = None,
        obstacles: Sequence[Sequence[float]] = (),
        d_min: float = 0.16,
        duration: float = 90.0,
        deadlock_time: float | None = 10.0,
        progress_tol: float = 0.02,
        animation: bool = False,
        name: str = "swarm",
        for_system: str | None = None,
    ):
        self.name, self.for_system = str(name), for_system
        self.n_agents = int(_positive("scenario.n_agents", n_agents))
        require(
            self.n_agents == as_number(n_agents, "scenario.n_agents"),
            "scenario.n_agents",
            f"must be an integer, got {n_agents}",
        )
        self.radius = _positive("scenario.radius", radius)
        self.d_min = _positive("scenario.d_min", d_min)
        self.duration = _positive("scenario.duration", duration)
        self.deadlock_time = _positive("scenario.deadlock_time", deadlock_time, allow_none=True)
        self.progress_tol = as_number(progress_tol, "scenario.progress_tol")
        require(self.progress_tol >= 0, "scenario.progress_tol", f"must be >= 0, got {progress_tol}")
        require(
            isinstance(center, (list, tuple)) and len(center) == 2,
            "scenario.center",
            f"must be [X, Y], got {center!r}",
        )
        self.center = [as_number(c, f"scenario.center[{i}]") for i, c in enumerate(center)]
        self.angle0 = as_number(angle0, "scenario.angle0")
        self.goal_offset = (
            goal_offset if str(goal_offset) == "auto" else as_number(goal_offset, "scenario.goal_offset")
        )
        self.start_noise = dict(start_noise or {"position": 0.0, "heading": 0.0})
        self.obstacles = obstacles_from_list(obstacles)
        self.legacy, self.animation = legacy, bool(animation)

    def layout(self, rng: np.random.Generator | None = None, noise: dict | None = None):
        """Starts (N, n) and goals (N, 2); `noise` ({position, heading}) replaces `start_noise`."""
        from kcbf.sim.multi_agent import swap_layout

        noise = self.start_noise if noise is None else noise
        unknown = sorted(set(noise) - {"position", "heading"})
        require(
            not unknown,
            f"mc.start_noise.{unknown[0]}" if unknown else "",
            "unknown; known: position, heading",
        )
        return swap_layout(
            self.n_agents,
            self.radius,
            center=self.center,
            angle0=self.angle0,
            position_noise=float(noise.get("position", 0.0)),
            heading_noise=float(noise.get("heading", 0.0)),
            goal_offset=self.goal_offset,
            rng=rng,
        )

    def check(self, system) -> None:
        super().check(system)
        starts, goals = self.layout(np.random.default_rng(0))
        require(
            starts.shape[1] == system.n,
            "scenario",
            f"{self.name} lays out [X, Y, v, theta] starts; system {system.name} has {system.n} states",
        )
        build(
            self.legacy,
            "scenario.legacy",
            goal=goals[0].tolist(),  # refuses another system now
            context={"system": system, "start": starts[0], "return_to_start": True},
        )

    def build_filter(self, ctrl, world, filter_cfg, variant=None):
        return self.make_filter(
            filter_cfg, controller=ctrl, n_agents=self.n_agents, obstacles=self.obstacles, d_min=self.d_min
        )

    def run(
        self, ctrl, world, filt, variant=None, rng=None, noise=None, record=True, progress=False
    ) -> Episode:
        from kcbf.eval.metrics import swarm_metrics
        from kcbf.sim.multi_agent import run_swarm_episode

        starts, goals = self.layout(rng, noise)
        legacies = [
            build(
                self.legacy,
                "scenario.legacy",
                goal=g.tolist(),
                context={"system": world, "start": s, "return_to_start": True},
            )
            for s, g in zip(starts, goals, strict=True)
        ]
        roll = run_swarm_episode(
            world,
            starts,
            legacies,
            filt,
            duration=self.duration,
            dt=float(ctrl.Ts),
            ts=float(ctrl.ts),
            deadlock_time=self.deadlock_time,
            progress_tol=self.progress_tol,
            record_predictions=record,
            progress=progress,
        )
        metrics = {
            "scenario": self.name,
            "alpha": getattr(filt, "alpha", float("nan")),
            **certificate_metrics(filt),
            **swarm_metrics(roll, self.obstacles, legacies, d_min=self.d_min),
        }
        arrays = {
            "t": roll.t,
            "x": roll.x,
            "u": roll.u,
            "u_nominal": roll.u_nominal,
            "fallback": roll.fallback,
            "predictions": roll.predictions,
            "bounds": roll.bounds,
            "phase": roll.phase,
            "starts": roll.starts,
            "goals": roll.goals,
            "control_step_time": roll.control_step_time,
            "obstacles": np.array([[o.cx, o.cy, o.r] for o in self.obstacles]).reshape(-1, 3),
        }
        return Episode(metrics, arrays, roll)

    def objective(self, metrics: dict) -> float:
        return float(metrics.get("min_pairwise_distance_m", metrics.get("min_obstacle_distance_m", np.nan)))

    def write(self, run_dir: Path, episodes: dict, writer=None) -> None:
        import matplotlib.pyplot as plt

        from kcbf.eval.metrics import pairwise_distances
        from kcbf.eval.plots import animate_swarm, plot_swarm

        (ep,) = episodes.values()
        roll, m = ep.rollout, ep.metrics
        save_npz(run_dir / "rollout.npz", **ep.arrays)
        title = (
            f"{self.name}: {roll.x.shape[1]} robots, min distance "
            f"{m.get('min_pairwise_distance_m', float('nan')):.3f} m, collisions {m['collisions']}"
        )
        fig = plot_swarm(roll, self.obstacles, d_min=self.d_min, title=title)
        save_figure(fig, run_dir / "paths.png", dpi=110)
        if self.animation:
            animate_swarm(roll, self.obstacles, run_dir / "swap.gif", d_min=self.d_min, title=self.name)
        if writer is not None:
            writer.add_figure("charts/paths", fig)
            if roll.x.shape[1] > 1:
                dmin = pairwise_distances(roll.x[1:, :, :2]).min(axis=(1, 2))
                for i in range(roll.u.shape[0]):
                    writer.add_scalar("charts/min_pairwise_distance", float(dmin[i]), i)
            du = np.linalg.norm(roll.u - roll.u_nominal, axis=-1).mean(axis=1)
            for i in range(roll.u.shape[0]):
                writer.add_scalar("charts/intervention", float(du[i]), i)
                writer.add_scalar("charts/control_step_ms", float(roll.control_step_time[i] * 1e3), i)
            for k, v in scalars(m).items():
                writer.add_scalar(f"eval/{k}", v)
        plt.close(fig)

    def summarize(self, rows: list[dict]) -> dict:
        coll = [r["collisions"] for r in rows]
        return {
            "n_agents": self.n_agents,
            "radius_m": self.radius,
            "obstacles": [[o.cx, o.cy, o.r] for o in self.obstacles],
            "collision_episodes": int(sum(c > 0 for c in coll)),
            "collision_rate": float(np.mean([c > 0 for c in coll])),
            "collisions_robot_robot": int(sum(r.get("collisions_robot_robot", 0) for r in rows)),
            "collisions_robot_obstacle": int(sum(r.get("collisions_robot_obstacle", 0) for r in rows)),
            "completion_rate": float(np.mean([r["all_completed"] for r in rows])),
            "task_completion_rate": float(np.mean([r["completion_rate"] for r in rows])),
            "deadlock_episodes": [r["episode"] for r in rows if r["deadlock"]],
            "min_pairwise_distance_m": distribution(r.get("min_pairwise_distance_m") for r in rows),
            "min_obstacle_distance_m": distribution(r.get("min_obstacle_distance_m") for r in rows),
            "time_to_complete_s": distribution(r["time_to_complete_s"] for r in rows),
            "fallback_steps_total": int(sum(r["fallback_steps"] for r in rows)),
            "mean_intervention": float(np.mean([r["mean_intervention"] for r in rows])),
            "control_step_ms_median": float(
                np.median([r.get("control_step_ms_median", np.nan) for r in rows])
            ),
            "per_agent_ms_median": float(np.median([r.get("per_agent_ms_median", np.nan) for r in rows])),
        }

    def summary_table(self, s: dict) -> str:
        """One-row markdown table of a Monte Carlo summary (the docs' form)."""
        d, o = s["min_pairwise_distance_m"], s["min_obstacle_distance_m"]
        obs = f"{o['min']:.3f} / {o['median']:.3f}" if o else "—"
        dist = f"{d['min']:.3f} / {d['p5']:.3f} / {d['median']:.3f}" if d else "—"
        return (
            "| scenario | robots | episodes | collisions (robot-robot / obstacle) | completion | deadlocks | "
            "min distance m (min / p5 / median) | min obstacle clearance m (min / median) | control step ms "
            "(all agents, median) |\n|---|---|---|---|---|---|---|---|---|\n"
            f"| {s['scenario']} | {s['n_agents']} | {s['episodes']} | {s['collision_episodes']} episodes "
            f"({s['collisions_robot_robot']} / {s['collisions_robot_obstacle']}) | "
            f"{s['completion_rate']:.0%} | "
            f"{len(s['deadlock_episodes'])} | {dist} | {obs} | {s['control_step_ms_median']:.1f} |"
        )

    def write_monte_carlo(self, run_dir: Path, rows: list[dict], worst) -> None:
        """The distance histogram and the paths of the closest episode (`worst`: (episode, Episode))."""
        import matplotlib.pyplot as plt

        from kcbf.eval.plots import plot_min_distance_histogram, plot_swarm

        mins = [r["min_pairwise_distance_m"] for r in rows if r.get("min_pairwise_distance_m") is not None]
        if mins:
            fig = plot_min_distance_histogram(
                np.array(mins), self.d_min, title=f"{self.name}, {self.n_agents} robots, {len(rows)} episodes"
            )
            save_figure(fig, run_dir / "min_distance_hist.png", dpi=110)
            plt.close(fig)
        e_w, ep = worst
        fig = plot_swarm(
            ep.rollout, self.obstacles, d_min=self.d_min, title=f"{self.name}: closest episode ({e_w})"
        )
        save_figure(fig, run_dir / "worst_paths.png", dpi=110)
        plt.close(fig)

    def mc_key(self, metrics: dict) -> float:
        """The Monte Carlo 'worst episode' ranks by this (smaller is worse)."""
        return float(metrics.get("min_pairwise_distance_m", metrics.get("min_obstacle_distance_m", 0.0)))
