"""Linear state feedback backup pi(x) = clip(-K (x - x_ref)) for the smooth test systems.

Its closed loop is C^infinity wherever the clip is inactive (the operating box of the shipped configs keeps
it inactive), so it has a hyperbolic equilibrium at x_ref when F - G K (linearised) has no eigenvalue on the
imaginary axis. It declares what it is, `clipped_affine_feedback()` (u = clip(L x + l, lo, hi) with L = -K,
l = K x_ref and the system's input box): on a system that declares `linear_dynamics()` (`LinearSystem`) kcbf
certifies the bound's flow gains itself, clip included (`kcbf.bounds.pwa`); on any other system
(`SlowManifold`) the gains are pac or estimated (`bound.gains`).
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike

from kcbf.backup.base import BackupPolicy
from kcbf.systems.base import ControlAffineSystem


class LinearFeedback(BackupPolicy):
    """pi(x) = clip(-K (x - x_ref)) to the input box.

    Args:
        system: a system with n states and m inputs.
        gain: (m, n) K; None gives zero feedback (the drift alone must then be stable).
        x_ref: (n,) the equilibrium the feedback regulates to (default 0).

    Raises:
        ValueError: gain not (m, n) or x_ref not (n,).
    """

    name = "linear_feedback"

    def __init__(
        self, system: ControlAffineSystem, gain: ArrayLike | None = None, x_ref: ArrayLike | None = None
    ):
        super().__init__(system)
        n, m = system.n, system.m
        K = np.zeros((m, n)) if gain is None else np.asarray(gain, dtype=np.float64)
        if K.shape != (m, n):
            raise ValueError(
                f"backup.gain: expected an ({m}, {n}) matrix for system {system.name}, got {K.shape}"
            )
        r = np.zeros(n) if x_ref is None else np.asarray(x_ref, dtype=np.float64)
        if r.shape != (n,):
            raise ValueError(f"backup.x_ref: expected {n} values, got {r.shape}")
        self.K = torch.as_tensor(K)
        self.x_ref = torch.as_tensor(r)
        self.equilibrium = self.x_ref.clone()
        self.smooth = True

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        u = -(x - self.x_ref.to(x)) @ self.K.to(x).T
        return self.system.clip_input(u)

    def clipped_affine_feedback(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """pi(x) = clip(L x + l, lo, hi): L (m, n) = -K, l (m,) = K x_ref, lo, hi (m,) the input box (the
        capability `clipped_affine_feedback` of `kcbf.backup.base.BackupPolicy`)."""
        K = self.K.numpy()
        return -K, K @ self.x_ref.numpy(), self.system.u_min.numpy(), self.system.u_max.numpy()

    def config(self) -> dict:
        return {"gain": self.K.tolist(), "x_ref": self.x_ref.tolist()}
