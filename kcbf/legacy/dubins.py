"""The Dubins car's legacy controller of the paper's scenarios (V.A, V.B): straight to a goal and back."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from kcbf.systems.dubins import DubinsCar


class GoToGoalAndReturn:
    """Drive straight to `goal`, then back to `start` (paper V.A), for one Dubins car.

    u0 = [k_v (v_ref - v), k_theta wrap(theta_ref - theta)], clipped to the input bounds, with
    theta_ref the bearing to the current target and v_ref = min(v_max, k_d dist) * max(0, cos(heading error)).
    Phases: 0 = to goal, 1 = back to start, 2 = done (stop).

    Optional keep-right detour (`detour_after` seconds, default None = off, the paper's greedy controller):
    when the distance to the current target has not dropped by `progress_tol` for `detour_after` s and the
    speed is below `blocked_speed` (the robot is blocked, e.g. stopped by a safety filter in front of an
    obstacle or another robot), theta_ref is turned `detour_angle` rad to the right for `detour_time` s. It
    only changes the nominal input; the safety filter still decides what is applied. `detours` counts them.

    Args:
        goal: [gx, gy] (m), or a longer state whose first two entries are the goal.
        system: the `DubinsCar` (its speed and input bounds).
        start: the start state; its [X, Y] is where the car returns to.
        return_to_start: drive back to the start after the goal (else stop at the goal).
        k_v: speed gain (1/s).
        k_theta: heading gain (1/s).
        k_d: v_ref per metre of distance to the target (1/s).
        tol: a target within this distance is reached (m).
        detour_after: seconds without progress before a detour; None: never (the paper's controller).
        detour_time: length of a detour (s).
        detour_angle: how far theta_ref turns to the right during a detour (rad).
        progress_tol: the distance drop that counts as progress (m).
        blocked_speed: below this speed a robot without progress is blocked (m/s).

    Raises:
        ValueError: a system that is not a Dubins car, a start or goal without [X, Y], detour times <= 0.
    """

    def __init__(
        self,
        goal: ArrayLike,
        system: DubinsCar,
        start: ArrayLike,
        return_to_start: bool = True,
        k_v: float = 2.0,
        k_theta: float = 3.0,
        k_d: float = 1.0,
        tol: float = 0.05,
        detour_after: float | None = None,
        detour_time: float = 3.0,
        detour_angle: float = math.pi / 2,
        progress_tol: float = 0.02,
        blocked_speed: float = 0.02,
    ):
        from kcbf.systems.dubins import DubinsCar

        if not isinstance(system, DubinsCar):
            raise ValueError(
                f"scenario.legacy: {type(self).__name__} drives a Dubins car (x = [X, Y, v, theta]); "
                f"the system is {system.name} ({type(system).__module__}.{type(system).__name__}): "
                f"set scenario.legacy._target_ to a controller for it"
            )
        self.start = np.asarray(start, dtype=np.float64)[:2]
        self.goal = np.asarray(goal, dtype=np.float64)[:2]
        if self.start.shape != (2,) or self.goal.shape != (2,):
            raise ValueError("scenario.start / scenario.goal: need at least [X, Y]")
        self.v_max, self.k_v, self.k_theta, self.k_d, self.tol = system.max_speed, k_v, k_theta, k_d, tol
        self.u_min, self.u_max = system.u_min.numpy(), system.u_max.numpy()
        self.return_to_start = return_to_start
        self.phase = 0
        self.reached_goal_at: float | None = None
        self.returned_at: float | None = None
        if detour_after is not None and not (detour_after > 0 and detour_time > 0):
            raise ValueError(
                "scenario.legacy: detour_after and detour_time must be > 0 (or detour_after null)"
            )
        self.detour_after, self.detour_time, self.detour_angle = detour_after, detour_time, detour_angle
        self.progress_tol, self.blocked_speed = progress_tol, blocked_speed
        self.detours = 0
        self._best, self._last_progress, self._detour_until, self._phase_seen = math.inf, 0.0, -math.inf, 0

    @property
    def target(self) -> np.ndarray:
        """The current target [X, Y]: the goal, then the start."""
        return self.goal if self.phase == 0 else self.start

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        """The nominal input (the legacy protocol, `kcbf.legacy`).

        Args:
            t: time (s).
            x: (4,) state [X, Y, v, theta].

        Returns:
            (2,) input u0 = [a, r] inside the input bounds.
        """
        X, Y, v, th = x
        d = self.target - np.array([X, Y])
        dist = float(np.hypot(*d))
        if self.phase < 2 and dist < self.tol:
            if self.phase == 0:
                self.reached_goal_at = t
                self.phase = 1 if self.return_to_start else 2
            else:
                self.returned_at = t
                self.phase = 2
            d = self.target - np.array([X, Y])
            dist = float(np.hypot(*d))
        if self.phase == 2:
            return np.clip(np.array([-self.k_v * v, 0.0]), self.u_min, self.u_max)
        bearing = math.atan2(d[1], d[0])
        if self.detour_after is not None:
            bearing -= self.detour_angle * self._detour(dist, t, abs(v))
        err = bearing - th
        err = (err + math.pi) % (2 * math.pi) - math.pi
        v_ref = min(self.v_max, self.k_d * dist) * max(0.0, math.cos(err))
        u = np.array([self.k_v * (v_ref - v), self.k_theta * err])
        return np.clip(u, self.u_min, self.u_max)

    def _detour(self, dist: float, t: float, speed: float) -> bool:
        """Progress bookkeeping of the keep-right rule; True while a detour is on."""
        if self.phase != self._phase_seen:
            self._phase_seen, self._best = self.phase, math.inf
        if dist < self._best - self.progress_tol:
            self._best, self._last_progress = dist, t
        if (
            t >= self._detour_until
            and t - self._last_progress >= self.detour_after
            and speed < self.blocked_speed
        ):
            self._detour_until = t + self.detour_time
            self._last_progress = self._detour_until  # measure progress again after the detour
            self._best = math.inf
            self.detours += 1
        return t < self._detour_until
