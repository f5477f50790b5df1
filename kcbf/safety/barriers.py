"""Position barriers h(p) >= 0 and their robust versions over error balls.

For a ball of radius rho around a predicted position p_hat, the worst case of a distance barrier is a
barrier with the radius inflated by rho:

    min_{||p - p_hat|| <= rho} ||p - c||^2 - r^2 >= 0   <=>   ||p_hat - c||^2 - (r + rho)^2 >= 0,

so the robust constraint uses h_rho(p) = ||p - c||^2 - (r + rho)^2 with gradient 2 (p - c).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CircleObstacle:
    """Disc obstacle centred at (cx, cy) with radius r."""

    cx: float
    cy: float
    r: float

    def __post_init__(self):
        if not (np.isfinite([self.cx, self.cy, self.r]).all() and self.r > 0):
            raise ValueError(f"scenario.obstacles: need finite [cx, cy, r] with r > 0, got {[self.cx, self.cy, self.r]}")

    def h(self, p: np.ndarray, rho: np.ndarray | float = 0.0) -> np.ndarray:
        """Robust barrier value. p: (..., 2), rho broadcastable to p[..., 0] -> (...)."""
        d = p - np.array([self.cx, self.cy])
        return np.einsum("...i,...i->...", d, d) - (self.r + rho) ** 2

    def grad(self, p: np.ndarray) -> np.ndarray:
        """dh/dp: (..., 2) -> (..., 2)."""
        return 2.0 * (p - np.array([self.cx, self.cy]))


def obstacles_from_list(items) -> list[CircleObstacle]:
    """[[cx, cy, r], ...] -> obstacles (empty list allowed)."""
    out = []
    for i, o in enumerate(items or []):
        vals = list(o)
        if len(vals) != 3:
            raise ValueError(f"scenario.obstacles[{i}]: expected [cx, cy, r], got {vals}")
        out.append(CircleObstacle(*(float(v) for v in vals)))
    return out


def pairwise_distance_barrier(p_i: np.ndarray, p_j: np.ndarray, d_min: float, rho=0.0) -> np.ndarray:
    """h = ||p_i - p_j||^2 - (d_min + rho)^2. (..., 2), (..., 2) -> (...)."""
    d = p_i - p_j
    return np.einsum("...i,...i->...", d, d) - (d_min + rho) ** 2
