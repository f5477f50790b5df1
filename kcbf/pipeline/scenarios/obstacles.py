"""`ObstacleCourse`: one robot drives from a start to a goal past disc obstacles, its legacy controller
supervised by the robust Koopman CBF filter (paper V.A). Generic: any system with position coordinates,
any legacy controller (``scenario.legacy._target_``); the paper's two set-ups are instances of it
(conf/scenario/obstacle_sim.yaml, robotarium.yaml, written for the Dubins car)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kcbf._io import save_figure, save_npz
from kcbf.config_checks import as_number, require
from kcbf.pipeline.common import scalars
from kcbf.pipeline.plugins import build
from kcbf.pipeline.scenarios.base import Episode, Scenario, certificate_metrics, perturb_starts
from kcbf.safety.barriers import obstacles_from_list


def _vector(key: str, values, length: int | None = None) -> np.ndarray:
    require(isinstance(values, (list, tuple)), key, f"must be a list of numbers, got {values!r}")
    out = np.array([as_number(v, f"{key}[{i}]") for i, v in enumerate(values)], dtype=np.float64)
    require(length is None or out.shape == (length,), key, f"must have {length} entries, got {len(out)}")
    return out


class ObstacleCourse(Scenario):
    """One robot drives from a start to a goal (and back) past circular obstacles (paper V.A;
    ``scenario=obstacles``, ``obstacle_sim``, ``robotarium``).

    Args:
        start: the start state (n,) in the system's coordinates.
        goal: the goal position (2,) in its first two position coordinates.
        duration: seconds simulated (the control period is the checkpoint's Ts).
        legacy: the legacy controller's config node (``_target_`` and options; `kcbf.legacy` protocol); it
            is built with goal=..., and with system, start and return_to_start when it takes them.
        obstacles: [[cx, cy, r], ...] discs (may be empty).
        goal_tolerance: m; the goal (and, with return_to_start, the start) counts as reached closer than
            this.
        return_to_start: the task is to come back too (metrics report the return).
        name: a label (`Scenario.name`).
        for_system: the system the numbers are written for (`Scenario.for_system`).

    Raises:
        ValueError: an option of the wrong type or range, naming `scenario.<key>`.
    """

    filter_kinds = ("robust",)

    def __init__(
        self,
        start: Sequence[float],
        goal: Sequence[float],
        duration: float,
        legacy: dict,
        obstacles: Sequence[Sequence[float]] = (),
        goal_tolerance: float = 0.05,
        return_to_start: bool = False,
        name: str = "obstacles",
        for_system: str | None = None,
    ):
        self.name, self.for_system = str(name), for_system
        self.start = _vector("scenario.start", start)
        self.goal = _vector("scenario.goal", goal, 2)
        self.duration = as_number(duration, "scenario.duration")
        require(self.duration > 0, "scenario.duration", f"must be > 0, got {duration}")
        self.goal_tolerance = as_number(goal_tolerance, "scenario.goal_tolerance")
        require(self.goal_tolerance > 0, "scenario.goal_tolerance", f"must be > 0, got {goal_tolerance}")
        require(
            isinstance(return_to_start, bool),
            "scenario.return_to_start",
            f"must be true or false, got {return_to_start!r}",
        )
        self.return_to_start = return_to_start
        self.obstacles = obstacles_from_list(obstacles)
        self.legacy = legacy

    def check(self, system) -> None:
        super().check(system)
        require(
            self.start.shape == (system.n,),
            "scenario.start",
            f"expected {system.n} numbers {list(system.state_names)}, got {self.start.tolist()}",
        )
        require(
            len(system.position_coords) >= 2,
            "scenario",
            f"{self.name} needs two position coordinates; {system.name} has {list(system.position_coords)}",
        )
        self._legacy(system, self.start)  # a controller written for another system refuses it now

    def _legacy(self, world, start: np.ndarray):
        """The legacy controller, built for `world` from `start` (`kcbf.legacy` protocol)."""
        if isinstance(self.legacy, dict) and self.legacy.get("_target_") in (None, "???"):
            raise ValueError(
                "scenario.legacy._target_: must be set: the legacy controller to filter "
                "(<module>.<Class>, built as Class(goal=[gx, gy], **options))"
            )
        return build(
            self.legacy,
            "scenario.legacy",
            goal=self.goal.tolist(),
            context={"system": world, "start": start, "return_to_start": self.return_to_start},
        )

    def build_filter(self, ctrl, world, filter_cfg, variant=None):
        return self.make_filter(filter_cfg, controller=ctrl, obstacles=self.obstacles)

    def run(
        self, ctrl, world, filt, variant=None, rng=None, noise=None, record=True, progress=False
    ) -> Episode:
        from kcbf.eval.metrics import episode_metrics
        from kcbf.sim.closed_loop import run_episode

        if noise:
            start = perturb_starts(
                self.start[None],
                rng,
                noise,
                world.position_coords,
                sorted(dict(world.periodic_coords)),
                f"system {world.name}",
            )[0]
        else:
            start = self.start
        legacy = self._legacy(world, start)
        roll = run_episode(
            world,
            start,
            legacy,
            filt,
            duration=self.duration,
            dt=float(ctrl.Ts),
            ts=float(ctrl.ts),
            progress=progress,
        )
        pos = tuple(world.position_coords)[:2]
        metrics = {
            "scenario": self.name,
            **certificate_metrics(filt),
            **episode_metrics(
                roll,
                self.obstacles,
                goal=self.goal,
                start=start[list(pos)],
                tol=self.goal_tolerance,
                return_to_start=self.return_to_start,
                position=pos,
            ),
        }
        arrays = {
            "t": roll.t,
            "x": roll.x,
            "u": roll.u,
            "u_nominal": roll.u_nominal,
            "x_fine": roll.x_fine,
            "fallback": roll.fallback,
            "predictions": roll.predictions,
            "bounds": roll.bounds,
            "obstacles": _obstacle_array(self.obstacles),
        }
        roll.position, roll.start = pos, start
        return Episode(metrics, arrays, roll)

    def write(self, run_dir: Path, episodes: dict, writer=None) -> None:
        import matplotlib.pyplot as plt

        from kcbf.eval.plots import plot_path

        (ep,) = episodes.values()
        roll = ep.rollout
        save_npz(run_dir / "rollout.npz", **ep.arrays)
        fig = plot_path(
            roll,
            self.obstacles,
            start=roll.start[list(roll.position)],
            goal=self.goal,
            title=f"{self.name}: robust Koopman CBF filter",
            position=roll.position,
        )
        save_figure(fig, run_dir / "path.png", dpi=130)
        if writer is not None:
            writer.add_figure("charts/path", fig)
            hmin = _per_step_min_barrier(roll, self.obstacles)
            for i in range(roll.u.shape[0]):
                if np.isfinite(hmin[i]):  # NaN without obstacles
                    writer.add_scalar("charts/min_true_barrier", hmin[i], i)
                du = float(np.linalg.norm(roll.u[i, 0] - roll.u_nominal[i, 0]))
                writer.add_scalar("charts/intervention", du, i)
                if np.isfinite(roll.bounds[i, 0, -1]):
                    writer.add_scalar("charts/bound_K", float(roll.bounds[i, 0, -1]), i)
            for k, v in scalars(ep.metrics).items():
                writer.add_scalar(f"eval/{k}", v)
        plt.close(fig)


def _obstacle_array(obstacles) -> np.ndarray:
    return np.array([[o.cx, o.cy, o.r] for o in obstacles]).reshape(-1, 3)


def _per_step_min_barrier(roll, obstacles) -> np.ndarray:
    if not obstacles:
        return np.full(roll.u.shape[0], math.nan)
    p = roll.x[1:, 0, list(roll.position)]
    return np.min(np.stack([o.h(p) for o in obstacles], axis=1), axis=1)
