"""Small smooth test systems with a hyperbolic equilibrium under a linear-feedback backup (tests, the
eigenfunction dictionary, learned-lift experiments).

LinearSystem:    x_dot = F x + G u.
SlowManifold:    x1_dot = m x1 + u1,   x2_dot = l (x2 - x1^2) + u2   (Brunton et al. 2016's example).

Under the backup u = -K x with K = [[k, 0], [0, 0]] the slow-manifold closed loop
    x1_dot = (m - k) x1,   x2_dot = l (x2 - x1^2)
has a *known finite Koopman-invariant lift*: with a = m - k, z = (x1, x2, x1^2) obeys z_dot = L z,
L = [[a, 0, 0], [0, l, -l], [0, 0, 2a]], eigenvalues a, l, 2a, and eigenfunctions
    psi_a = x1,   psi_l = x2 - b x1^2 (b = l / (l - 2a)),   psi_2a = x1^2.
Both are simulated by classical RK4 on each zero-order-hold inner step (the base class).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numpy.typing import ArrayLike

from kcbf.systems.base import ControlAffineSystem


class _SmoothTestSystem(ControlAffineSystem):
    """Shared parts: input box, symmetry 'none', configured max speed."""

    position_coords = (0, 1)

    def _init_common(self, m: int, u_max: float, max_speed: float):
        for key, val in (("u_max", u_max), ("max_speed", max_speed)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"system.{key}: must be a positive finite number, got {val}")
        self.m = int(m)
        self.u_bound = float(u_max)
        self._max_speed = float(max_speed)
        self._u_max = torch.full((self.m,), self.u_bound, dtype=torch.float64)
        self.input_names = tuple(f"u{i}" for i in range(self.m))
        self.equilibrium = torch.zeros(self.n, dtype=torch.float64)

    @property
    def max_speed(self) -> float:
        """Configured bound on ||d position / dt|| over the operating box (system.max_speed)."""
        return self._max_speed

    @property
    def u_max(self) -> torch.Tensor:
        return self._u_max

    symmetry_kinds = ("auto", "none")


class LinearSystem(_SmoothTestSystem):
    """x_dot = F x + G u (n >= 2 states; the first two are the bounded 'position').

    Args:
        F: (n, n) drift matrix.
        G: (n, m) input matrix.
        u_max: symmetric input bound: every input in [-u_max, u_max].
        max_speed: bound on the speed of (x0, x1) over the operating box (`max_speed`).

    Raises:
        ValueError: F not square with n >= 2, G not (n, m), a bound not positive and finite.
    """

    name = "linear"
    version = "1"

    def __init__(
        self,
        F: ArrayLike = ((0.0, 1.0), (-1.0, -0.5)),
        G: ArrayLike = ((0.0,), (1.0,)),
        u_max: float = 100.0,
        max_speed: float = 5.0,
    ):
        F = np.asarray(F, dtype=np.float64)
        G = np.asarray(G, dtype=np.float64)
        if F.ndim != 2 or F.shape[0] != F.shape[1] or F.shape[0] < 2:
            raise ValueError(f"system.F: must be a square (n, n) matrix with n >= 2, got shape {F.shape}")
        if G.ndim != 2 or G.shape[0] != F.shape[0]:
            raise ValueError(f"system.G: must be (n, m) with n = {F.shape[0]}, got shape {G.shape}")
        self.n = F.shape[0]
        self.F_mat = torch.as_tensor(F)
        self.G_mat = torch.as_tensor(G)
        self.state_names = tuple(f"x{j}" for j in range(self.n))
        self._init_common(G.shape[1], u_max, max_speed)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.F_mat.to(x).T

    def linear_dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """(F (n, n), G (n, m)) of x' = F x + G u: the capability `linear_dynamics` of
        `kcbf.systems.base.ControlAffineSystem` (kcbf's piecewise-affine certifier reads it)."""
        return self.F_mat.numpy().copy(), self.G_mat.numpy().copy()

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.G_mat.to(x).expand(x.shape[0], *self.G_mat.shape)

    def config(self) -> dict:
        return {
            "F": self.F_mat.tolist(),
            "G": self.G_mat.tolist(),
            "u_max": self.u_bound,
            "max_speed": self._max_speed,
        }


class SlowManifold(_SmoothTestSystem):
    """x1_dot = m x1 + u1, x2_dot = l (x2 - x1^2) + u2 (module docstring).

    Args:
        mu: m, the x1 rate (open loop; > 0 is unstable).
        lam: l, the rate towards the slow manifold.
        u_max: symmetric input bound.
        max_speed: bound on the speed of (x1, x2) over the operating box (`max_speed`).

    Raises:
        ValueError: a non-finite rate or a bound not positive and finite.
    """

    name = "slow_manifold"
    version = "1"
    n = 2
    state_names = ("x1", "x2")

    def __init__(self, mu: float = 0.5, lam: float = -3.0, u_max: float = 100.0, max_speed: float = 10.0):
        for key, val in (("mu", mu), ("lam", lam)):
            if not math.isfinite(val):
                raise ValueError(f"system.{key}: must be finite, got {val}")
        self.mu, self.lam = float(mu), float(lam)
        self._init_common(2, u_max, max_speed)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((self.mu * x1, self.lam * (x2 - x1 * x1)), dim=1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return torch.eye(2, dtype=x.dtype, device=x.device).expand(x.shape[0], 2, 2)

    def config(self) -> dict:
        return {"mu": self.mu, "lam": self.lam, "u_max": self.u_bound, "max_speed": self._max_speed}
