"""Abstract control-affine system x_dot = f(x) + g(x) u, batched over the first dimension."""

from __future__ import annotations

import abc

import numpy as np
import torch


class ControlAffineSystem(abc.ABC):
    """Contract for every system.

    Attributes:
        name: registry name, stored in checkpoints.
        version: bumped whenever the dynamics change, so old checkpoints are recognised.
        n, m: state and input dimensions.
        state_names, input_names: labels for plots and metrics.
        u_min, u_max: (m,) float64 input bounds (the set U of the paper).
        position_coords: indices of the Cartesian position in x (used by barriers and bounds).
        periodic_coords: {index: period} of coordinates the flow is periodic in (Phi(x + P e_j) =
            Phi(x) + P e_j), e.g. a heading angle; the controller predicts from such a coordinate wrapped
            towards its data (`kcbf.export.Controller`).
    """

    name: str
    version: str
    n: int
    m: int
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    position_coords: tuple[int, ...]
    periodic_coords: dict[int, float] = {}

    @property
    def max_speed(self) -> float:
        """Upper bound on ||d position / dt|| (used for the inter-sample margin of Assumption 1)."""
        raise NotImplementedError(f"{type(self).__name__} does not state a maximum speed")

    @property
    def u_min(self) -> torch.Tensor:
        """Lower input bounds (m,); symmetric bounds (-u_max) unless a system overrides it."""
        return -self.u_max

    @property
    @abc.abstractmethod
    def u_max(self) -> torch.Tensor: ...

    @abc.abstractmethod
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift. x: (B, n) -> (B, n)."""

    @abc.abstractmethod
    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix. x: (B, n) -> (B, n, m)."""

    def g_np(self, x: np.ndarray) -> np.ndarray:
        """`g` in numpy for the per-control-step path: (B, n) float64 -> (B, n, m)."""
        with torch.no_grad():
            return self.g(torch.from_numpy(x)).numpy()

    def xdot(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Vector field. x: (B, n), u: (B, m) -> (B, n)."""
        return self.f(x) + torch.einsum("bnm,bm->bn", self.g(x), u)

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """Advance the true (world) system by dt with u held constant (zero-order hold).

        The default is one classical RK4 step; systems with a closed form override it.
        x: (B, n), u: (B, m) -> (B, n).
        """
        k1 = self.xdot(x, u)
        k2 = self.xdot(x + 0.5 * dt * k1, u)
        k3 = self.xdot(x + 0.5 * dt * k2, u)
        k4 = self.xdot(x + dt * k3, u)
        return self.project(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Apply state constraints of the physical system (e.g. speed saturation). (B, n) -> (B, n)."""
        return x

    def clip_input(self, u: torch.Tensor) -> torch.Tensor:
        """Clamp inputs to [u_min, u_max]. (B, m) -> (B, m)."""
        return torch.maximum(torch.minimum(u, self.u_max), self.u_min)

    def config(self) -> dict:
        """Constructor keyword arguments (plain types), stored in checkpoints."""
        return {}
