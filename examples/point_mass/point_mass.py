"""A robot kcbf does not ship: a planar point mass with a braking backup and a go-to-goal controller.

    x = [px, py, vx, vy],  u = [ax, ay] in [-a_max, a_max]^2,  p' = v,  v' = u.

Nothing here is registered anywhere: the stock CLI builds these classes from their `_target_` (see README.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.systems.base import ControlAffineSystem


class PointMass(ControlAffineSystem):
    """Double integrator in the plane; speeds are kept within v_max per axis by its controllers."""

    name = "point_mass"
    version = "1"
    n, m = 4, 2
    state_names = ("px", "py", "vx", "vy")
    input_names = ("ax", "ay")
    position_coords = (0, 1)
    translation_coords = (0, 1)  # the dynamics and the backup ignore where the robot is

    def __init__(self, a_max: float = 1.0, v_max: float = 0.5):
        if not (a_max > 0 and v_max > 0):
            raise ValueError(f"system.a_max, system.v_max: must be > 0, got {a_max}, {v_max}")
        self.a_max, self.v_max = float(a_max), float(v_max)
        self._u_max = torch.tensor([self.a_max, self.a_max], dtype=torch.float64)

    @property
    def max_speed(self) -> float:
        return self.v_max * math.sqrt(2.0)

    @property
    def u_max(self) -> torch.Tensor:
        return self._u_max

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat((x[:, 2:4], torch.zeros_like(x[:, 2:4])), dim=1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        G = x.new_zeros(x.shape[0], 4, 2)
        G[:, 2, 0] = G[:, 3, 1] = 1.0
        return G

    def linear_dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """x' = F x + G u: the capability kcbf's piecewise-affine certifier reads (`kcbf.bounds.pwa`)."""
        F = np.zeros((4, 4))
        F[0, 2] = F[1, 3] = 1.0
        return F, np.vstack((np.zeros((2, 2)), np.eye(2)))

    def config(self) -> dict:
        return {"a_max": self.a_max, "v_max": self.v_max}


class Brake(BackupPolicy):
    """Full braking, linear below v_scale: a = -a_max clip(v / v_scale, -1, 1) on each axis."""

    name = "brake"
    version = "1"

    def __init__(self, system: PointMass, v_scale: float = 0.1):
        super().__init__(system)
        if not v_scale > 0:
            raise ValueError(f"backup.v_scale: must be > 0, got {v_scale}")
        self.v_scale = float(v_scale)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return -self.system.a_max * torch.clamp(x[:, 2:4] / self.v_scale, -1.0, 1.0)

    def certified_region(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 2:4].abs().amax(dim=1) <= self.system.v_max * (1 + 1e-12)

    def clipped_affine_feedback(self):
        """pi(x) = clip(L x + l, lo, hi): what this policy is, declared (no flow gain derived by hand); with
        the system's `linear_dynamics` kcbf certifies the bound's flow gains itself (`kcbf.bounds.pwa`)."""
        a, L = self.system.a_max, np.zeros((2, 4))
        L[0, 2] = L[1, 3] = -a / self.v_scale
        return L, np.zeros(2), np.full(2, -a), np.full(2, a)

    def config(self) -> dict:
        return {"v_scale": self.v_scale}


class GoToGoal:
    """Legacy controller: track the velocity kp (goal - p), capped at speed_share v_max per axis."""

    def __init__(self, goal, system, kp: float = 1.0, kv: float = 3.0, speed_share: float = 0.9):
        if not isinstance(system, PointMass):
            raise ValueError(f"scenario.legacy: GoToGoal drives a PointMass, not {system.name}")
        self.goal = np.asarray(goal, dtype=np.float64)
        self.kp, self.kv, self.v_cap = float(kp), float(kv), float(speed_share) * system.v_max
        self.a_max = system.a_max

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        v_ref = np.clip(self.kp * (self.goal - x[:2]), -self.v_cap, self.v_cap)
        return np.clip(self.kv * (v_ref - x[2:4]), -self.a_max, self.a_max)
