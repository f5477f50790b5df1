"""Position barriers h(p) >= 0 and their robust versions over error balls.

For a ball of radius rho around a predicted position p_hat, the worst case of a distance barrier is a
barrier with the radius inflated by rho:

    min_{||p - p_hat|| <= rho} ||p - c||^2 - r^2 >= 0   <=>   ||p_hat - c||^2 - (r + rho)^2 >= 0,

so the robust constraint uses h_rho(p) = ||p - c||^2 - (r + rho)^2 with gradient 2 (p - c).

`GroundParaboloid` is the landing pad's ground barrier in 3-D, with its exact worst case over a z interval
and a horizontal disc (its docstring).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from numbers import Real

import numpy as np

from kcbf.safety.certify import number


@dataclass(frozen=True)
class CircleObstacle:
    """Disc obstacle: the barrier h(p) = ||p - c||^2 - r^2 >= 0 outside it.

    Attributes:
        cx: centre, first position coordinate (m).
        cy: centre, second position coordinate (m).
        r: radius (m), > 0.

    Raises:
        ValueError: a value that is not a finite number, or r <= 0 (naming ``scenario.obstacles``).
    """

    cx: float
    cy: float
    r: float

    def __post_init__(self):
        vals = [self.cx, self.cy, self.r]
        if not (all(isinstance(v, Real) and not isinstance(v, bool) for v in vals)
                and np.isfinite(vals).all() and self.r > 0):
            raise ValueError(f"scenario.obstacles: need finite [cx, cy, r] with r > 0, got {vals}")

    def h(self, p: np.ndarray, rho: np.ndarray | float = 0.0) -> np.ndarray:
        """The robust barrier ||p - c||^2 - (r + rho)^2.

        Args:
            p: (..., 2) positions.
            rho: error radii, broadcastable to p[..., 0].

        Returns:
            (...) barrier values.
        """
        d = p - np.array([self.cx, self.cy])
        return np.einsum("...i,...i->...", d, d) - (self.r + rho) ** 2

    def grad(self, p: np.ndarray) -> np.ndarray:
        """dh/dp: (..., 2) -> (..., 2)."""
        return 2.0 * (p - np.array([self.cx, self.cy]))


@dataclass(frozen=True)
class GroundParaboloid:
    """Ground barrier h(p) = z - z0 - curvature (x^2 + y^2) >= 0 on positions p = (x, y, z): a paraboloid
    pad, lowest (z0) at its centre (x, y) = 0.

    Robust version: over the uncertainty set of a predicted position p_hat, the true z at most rz below
    z_hat and the true (x, y) in the disc of radius rxy around (x_hat, y_hat). h increases with z and
    decreases with r = ||(x, y)||, so its minimum over the set is at z_hat - rz and r_hat + rxy, exactly:

        min h = (z_hat - rz) - z0 - curvature (||(x_hat, y_hat)|| + rxy)^2.

    Args:
        z0: height of the pad's centre (m), a finite number.
        curvature: c >= 0 (1/m), finite.

    Raises:
        ValueError: naming scenario.ground.z0 or scenario.ground.curvature.
    """

    z0: float
    curvature: float

    def __post_init__(self):
        for key in _GROUND_RULES:
            object.__setattr__(self, key, _ground_number(key, getattr(self, key)))

    @classmethod
    def from_config(cls, ground: GroundParaboloid | Mapping | None) -> GroundParaboloid | None:
        """The ground barrier a config gives.

        Args:
            ground: None (no ground barrier), a `GroundParaboloid`, or a mapping {z0, curvature} (both
                required, as scenario.ground in the configs).

        Returns:
            A `GroundParaboloid`, or None.

        Raises:
            ValueError: naming scenario.ground (not a mapping, unknown keys) or the missing or bad key.
        """
        if ground is None or isinstance(ground, GroundParaboloid):
            return ground
        if not isinstance(ground, Mapping):
            raise ValueError(f"scenario.ground: must be a mapping {{z0, curvature}} or null, got {ground!r}")
        unknown = sorted(set(ground) - set(_GROUND_RULES))
        if unknown:
            raise ValueError(f"scenario.ground: unknown keys {unknown}; the ground barrier takes z0 and "
                             f"curvature")
        for key in _GROUND_RULES:  # in order, each checked before the next is asked for
            if key not in ground:
                raise ValueError(f"scenario.ground.{key}: required (the ground barrier z - z0 - curvature "
                                 f"(x^2 + y^2)), got {dict(ground)!r}")
            _ground_number(key, ground[key])
        return cls(ground["z0"], ground["curvature"])

    def radial(self, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        """h from the altitude and the horizontal distance from the pad centre: z - z0 - curvature r^2.

        Args:
            z: altitudes (m).
            r: distances ||(x, y)|| (m), broadcast with z.

        Returns:
            h, of their broadcast shape.
        """
        return z - self.z0 - self.curvature * r**2

    def h(self, p: np.ndarray, axis: int = -1) -> np.ndarray:
        """h(p) = z - z0 - curvature (x^2 + y^2).

        Args:
            p: positions, (x, y, z) along `axis`.
            axis: the coordinate axis of p.

        Returns:
            h, of p's shape without `axis`.
        """
        x, y, z = _xyz(p, axis)
        return z - self.z0 - self.curvature * (x**2 + y**2)

    def robust_h(self, p: np.ndarray, rz: np.ndarray | float = 0.0, rxy: np.ndarray | float = 0.0,
                 axis: int = -1) -> np.ndarray:
        """The exact worst case of h over the uncertainty set (class docstring):
        (z - rz) - z0 - curvature (||(x, y)|| + rxy)^2.

        Args:
            p: predicted positions, (x, y, z) along `axis`.
            rz: how far the true z may lie below the prediction (>= 0), broadcast with p's other axes.
            rxy: radius of the horizontal error disc (>= 0), likewise.
            axis: the coordinate axis of p.

        Returns:
            The robust barrier, of p's shape without `axis`.
        """
        x, y, z = _xyz(p, axis)
        return z - rz - self.z0 - self.curvature * (np.sqrt(x * x + y * y) + rxy) ** 2

    def grad(self, p: np.ndarray, rxy: np.ndarray | float = 0.0, axis: int = -1) -> np.ndarray:
        """Gradient of `robust_h` in p (rz enters additively): (-2 c R x / r, -2 c R y / r, 1) with
        r = ||(x, y)||, R = r + rxy (rxy = 0: the gradient of h, (-2 c x, -2 c y, 1)). At r = 0 with rxy > 0,
        the cone point of the robust barrier, the horizontal part is taken as 0 (r is floored at 1e-12).

        Args:
            p: positions, (x, y, z) along `axis`.
            rxy: radius of the horizontal error disc, broadcast with p's other axes.
            axis: the coordinate axis of p.

        Returns:
            The gradient, of p's shape, its coordinates along `axis`.
        """
        x, y, _ = _xyz(p, axis)
        r = np.sqrt(x * x + y * y)
        g = -2 * self.curvature * (r + rxy)
        rm = np.maximum(r, 1e-12)
        ndim = np.ndim(p)
        shape = list(np.shape(g))
        at = len(shape) - (ndim - 1 - axis % ndim)  # as many axes after the coordinates as in p
        shape.insert(at, 3)
        out = np.empty(shape)
        o = np.moveaxis(out, at, 0)
        o[0] = g * (x / rm)
        o[1] = g * (y / rm)
        o[2] = 1.0
        return out


_GROUND_RULES = {"z0": {}, "curvature": {"low": 0.0}}  # `number` bounds of GroundParaboloid's parameters


def _ground_number(key: str, value) -> float:
    """A checked parameter of `GroundParaboloid` (ValueError naming scenario.ground.<key>)."""
    return number(f"scenario.ground.{key}", value, **_GROUND_RULES[key])


def _xyz(p: np.ndarray, axis: int) -> np.ndarray:
    """The (x, y, z) of positions p (3 along `axis`), as a (3, ...) view."""
    if np.shape(p)[axis] != 3:
        raise ValueError(f"ground barrier: positions must have 3 coordinates (x, y, z) along axis {axis}, "
                         f"got shape {np.shape(p)}")
    return np.moveaxis(np.asarray(p), axis, 0)


def obstacles_from_list(
    items: Sequence[Sequence[float] | CircleObstacle] | None, key: str = "scenario.obstacles"
) -> list[CircleObstacle]:
    """Obstacles from a config's list.

    Args:
        items: [[cx, cy, r], ...] (empty or None: no obstacle); `CircleObstacle`s pass through.
        key: the config key for messages.

    Returns:
        The obstacles.

    Raises:
        ValueError: naming `key` for anything else, e.g. a flat list [cx, cy, r] (one obstacle is
            [[cx, cy, r]]).
    """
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


def pairwise_distance_barrier(
    p_i: np.ndarray, p_j: np.ndarray, d_min: float, rho: np.ndarray | float = 0.0
) -> np.ndarray:
    """The robust pair barrier h = ||p_i - p_j||^2 - (d_min + rho)^2.

    Args:
        p_i: (..., 2) positions of one robot.
        p_j: (..., 2) positions of the other.
        d_min: the distance to keep (m).
        rho: the two error radii together, broadcastable to (...).

    Returns:
        (...) barrier values.
    """
    d = p_i - p_j
    return np.einsum("...i,...i->...", d, d) - (d_min + rho) ** 2
