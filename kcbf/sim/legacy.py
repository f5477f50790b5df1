"""Legacy (nominal) controllers that the safety filter supervises."""

from __future__ import annotations

import math

import numpy as np


class GoToGoalAndReturn:
    """Drive straight to `goal`, then back to `start` (paper V.A), for one Dubins car.

    u0 = [k_v (v_ref - v), k_theta wrap(theta_ref - theta)], clipped to the input bounds, with
    theta_ref the bearing to the current target and v_ref = min(v_max, k_d dist) * max(0, cos(heading error)).
    Phases: 0 = to goal, 1 = back to start, 2 = done (stop).
    """

    def __init__(self, start, goal, v_max: float, u_min, u_max, k_v: float = 2.0, k_theta: float = 3.0,
                 k_d: float = 1.0, tol: float = 0.05, return_to_start: bool = True):
        self.start = np.asarray(start, dtype=np.float64)[:2]
        self.goal = np.asarray(goal, dtype=np.float64)[:2]
        if self.start.shape != (2,) or self.goal.shape != (2,):
            raise ValueError("scenario.start / scenario.goal: need at least [X, Y]")
        self.v_max, self.k_v, self.k_theta, self.k_d, self.tol = v_max, k_v, k_theta, k_d, tol
        self.u_min, self.u_max = np.asarray(u_min), np.asarray(u_max)
        self.return_to_start = return_to_start
        self.phase = 0
        self.reached_goal_at: float | None = None
        self.returned_at: float | None = None

    @property
    def target(self) -> np.ndarray:
        return self.goal if self.phase == 0 else self.start

    def __call__(self, x: np.ndarray, t: float = 0.0) -> np.ndarray:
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
        err = math.atan2(d[1], d[0]) - th
        err = (err + math.pi) % (2 * math.pi) - math.pi
        v_ref = min(self.v_max, self.k_d * dist) * max(0.0, math.cos(err))
        u = np.array([self.k_v * (v_ref - v), self.k_theta * err])
        return np.clip(u, self.u_min, self.u_max)
