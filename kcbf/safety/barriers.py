"""Position barriers h(p) >= 0 and their robust versions over error balls.

For a ball of radius rho around a predicted position p_hat, the worst case of a distance barrier is a
barrier with the radius inflated by rho:

    min_{||p - p_hat|| <= rho} ||p - c||^2 - r^2 >= 0   <=>   ||p_hat - c||^2 - (r + rho)^2 >= 0,

so the robust constraint uses h_rho(p) = ||p - c||^2 - (r + rho)^2 with gradient 2 (p - c).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Real

import numpy as np


@dataclass(frozen=True)
class CircleObstacle:
    """Disc obstacle centred at (cx, cy) with radius r."""

    cx: float
    cy: float
    r: float

    def __post_init__(self):
        vals = [self.cx, self.cy, self.r]
        if not (all(isinstance(v, Real) and not isinstance(v, bool) for v in vals)
                and np.isfinite(vals).all() and self.r > 0):
            raise ValueError(f"scenario.obstacles: need finite [cx, cy, r] with r > 0, got {vals}")

    def h(self, p: np.ndarray, rho: np.ndarray | float = 0.0) -> np.ndarray:
        """Robust barrier value. p: (..., 2), rho broadcastable to p[..., 0] -> (...)."""
        d = p - np.array([self.cx, self.cy])
        return np.einsum("...i,...i->...", d, d) - (self.r + rho) ** 2

    def grad(self, p: np.ndarray) -> np.ndarray:
        """dh/dp: (..., 2) -> (..., 2)."""
        return 2.0 * (p - np.array([self.cx, self.cy]))


def obstacles_from_list(items, key: str = "scenario.obstacles") -> list[CircleObstacle]:
    """[[cx, cy, r], ...] -> obstacles (empty list allowed); ValueError naming `key` for anything else, e.g.
    a flat list [cx, cy, r] (one obstacle is [[cx, cy, r]])."""
    if items is None:
        return []
    if isinstance(items, (str, bytes)) or not isinstance(items, Sequence):
        raise ValueError(f"{key}: expected a list of [cx, cy, r] triples, got {items!r}")
    out = []
    for i, o in enumerate(items):
        if isinstance(o, CircleObstacle):
            out.append(o)
            continue
        if isinstance(o, (str, bytes)) or not isinstance(o, Sequence):
            raise ValueError(f"{key}: expected a list of [cx, cy, r] triples, e.g. [[0.5, 0.0, 0.05]]; item "
                             f"{i} is {o!r} (a flat list [cx, cy, r] is one obstacle without its brackets)")
        vals = list(o)
        if len(vals) != 3 or not all(isinstance(v, Real) and not isinstance(v, bool) for v in vals):
            raise ValueError(f"{key}[{i}]: expected [cx, cy, r] (three numbers), got {vals}")
        out.append(CircleObstacle(*(float(v) for v in vals)))
    return out


def pairwise_distance_barrier(p_i: np.ndarray, p_j: np.ndarray, d_min: float, rho=0.0) -> np.ndarray:
    """h = ||p_i - p_j||^2 - (d_min + rho)^2. (..., 2), (..., 2) -> (...)."""
    d = p_i - p_j
    return np.einsum("...i,...i->...", d, d) - (d_min + rho) ** 2
