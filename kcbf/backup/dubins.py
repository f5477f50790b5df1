"""'Maximum brake and turn' backup for the Dubins car (SPEC §2).

    pi(x) = [-a_max sign(v), |v| r_max / v_max],   S0 = {v = 0}.

In discrete time a speed below ts * a_max / 2 after a step is set to zero (as in the authors' code), so the
car never chatters through v = 0 and S0 is invariant.

Certified flow gains (used by the error bound). For |v0| <= v_max the speed is v(s) = v0 - a_max sign(v0) s
until the stop at t_stop <= v_max / a_max (+ one inner step), and theta(s) = theta0 + (r_max/v_max) int |v|.
For position p = (X, Y):

    ||dp(t)/dtheta0|| = ||int_0^t v(s) [-sin, cos] ds|| <= int_0^t |v(s)| ds <= v_max tau - a_max tau^2 / 2,
    ||dp(t)/dv0||     <= int_0^tau sqrt(1 + ((r_max/v_max) (v_max - a_max s) (s + ts))^2) ds,

with tau = min(t, v_max / a_max + ts) (the zero-order hold delays the heading update by at most ts, hence
s + ts). X and Y enter with gain 1. The stop rule makes the sampled flow piecewise smooth: the end of the
stop can shift by one inner step at speed <= ts a_max, so a jump of at most 4 a_max ts^2 is added for t > 0.
The second integral is evaluated as an upper Riemann sum (the integrand is bounded on each cell by its
value at the cell's worst corner), so the gains are certificates, not estimates.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.systems.dubins import DubinsCar


class BrakeAndTurn(BackupPolicy):
    """Full braking while turning at a rate proportional to the speed, into S0 = {v = 0} (module docstring).

    Args:
        system: a `DubinsCar`.
        stop_tolerance: a speed at or below this after an inner step is set to 0 (`snap`); None:
            ts a_max / 2, as in the authors' code.
        s0_speed: radius of the speed ball the terminal barrier h^S = s0_speed^2 - v^2 admits (m/s).

    Raises:
        ValueError: a system that is not a `DubinsCar`.
    """

    name = "brake_and_turn"

    def __init__(self, system: DubinsCar, stop_tolerance: float | None = None, s0_speed: float = 0.01):
        if not isinstance(system, DubinsCar):
            raise ValueError("backup.name=brake_and_turn needs system=dubins")
        super().__init__(system)
        self.stop_tolerance = stop_tolerance
        self.s0_speed = float(s0_speed)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        s = self.system
        v = x[:, 2]
        return torch.stack((-s.a_max * torch.sign(v), v.abs() * (s.r_max / s.v_max)), dim=1)

    def snap(self, x: torch.Tensor, ts: float) -> torch.Tensor:
        tol = self.stop_tolerance if self.stop_tolerance is not None else ts * self.system.a_max / 2
        v = x[:, 2]
        # "<=" with a relative guard: a speed landing exactly on tol (e.g. v0 = 0.003 with ts a_max = 0.002)
        # would otherwise flip sign under full braking forever instead of reaching S0
        v = torch.where(v.abs() <= tol * (1 + 1e-9), torch.zeros_like(v), v)
        return torch.cat((x[:, :2], v[:, None], x[:, 3:]), dim=1)

    def terminal_barrier(self, x: torch.Tensor):
        """h^S = s0_speed^2 - v^2 (S0 inflated to a small speed ball)."""
        v = x[:, 2]
        grad = torch.zeros_like(x)
        grad[:, 2] = -2 * v
        return self.s0_speed**2 - v**2, grad

    def certified_region(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 2].abs() <= self.system.v_max * (1 + 1e-12)

    def pi_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B, 2): the formulas of `__call__`, written into one array (no stack)."""
        s = self.system
        if x.shape[0] == 1:  # one state: the same products in Python floats
            v = float(x[0, 2])
            sign = 1.0 if v > 0 else -1.0 if v < 0 else 0.0 if v == 0 else v  # np.sign (NaN stays NaN)
            return np.array([[sign * -s.a_max, abs(v) * (s.r_max / s.v_max)]])
        v = x[:, 2]
        out = np.empty((x.shape[0], 2))
        np.sign(v, out=out[:, 0])
        out[:, 0] *= -s.a_max
        np.abs(v, out=out[:, 1])
        out[:, 1] *= s.r_max / s.v_max
        return out

    def terminal_barrier_np(self, x: np.ndarray):
        grad = np.zeros(x.shape)
        if x.shape[0] == 1:  # one state (the filter's step): Python floats, the same products
            v = float(x[0, 2])
            grad[0, 2] = v * -2
            return np.array([self.s0_speed * self.s0_speed - v * v]), grad  # v * v: inf, where v**2 raises
        v = x[:, 2]
        np.multiply(v, -2, out=grad[:, 2])
        return self.s0_speed**2 - v**2, grad

    def certified_region_np(self, x: np.ndarray) -> np.ndarray:
        if x.shape[0] == 1:  # one state: a Python comparison (NaN is outside, as in numpy)
            return np.array([abs(float(x[0, 2])) <= self.system.v_max * (1 + 1e-12)])
        return np.abs(x[:, 2]) <= self.system.v_max * (1 + 1e-12)

    def flow_gain(self, times: torch.Tensor, coords: tuple[int, ...], components: tuple[int, ...],
                  ts: float = 0.02, cells: int = 4000) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The certified gains of the module docstring (`BackupPolicy.flow_gain`).

        Args:
            times: (K+1,) the sample times t_k (s).
            coords: the distance coordinates; gains exist for X, Y (0, 1), v (2) and theta (3).
            components: the bounded output, (0, 1) = (X, Y) only.
            ts: the zero-order-hold inner step (s).
            cells: cells of the upper Riemann sum of the speed gain.

        Returns:
            (G (K+1, len(coords)), jump (K+1,)), or None for another output or coordinate.
        """
        s = self.system
        if tuple(components) != (0, 1):
            return None
        t = times.to(torch.float64)
        t_stop = s.v_max / s.a_max + ts
        tau = torch.clamp(t, max=t_stop)
        gains = []
        for j in coords:
            if j in (0, 1):
                gains.append(torch.ones_like(t))
            elif j == 3:
                gains.append(s.v_max * tau - 0.5 * s.a_max * torch.clamp(tau, max=s.v_max / s.a_max) ** 2)
            elif j == 2:
                gains.append(self._speed_gain(tau, ts, cells))
            else:
                return None
        jump = torch.where(t > 0, torch.full_like(t, 4 * s.a_max * ts**2), torch.zeros_like(t))
        return torch.stack(gains, dim=1), jump

    def _speed_gain(self, tau: torch.Tensor, ts: float, cells: int) -> torch.Tensor:
        s = self.system
        out = torch.zeros_like(tau)
        for i, ti in enumerate(tau.tolist()):
            if ti <= 0:
                continue
            edges = torch.linspace(0.0, ti, cells + 1, dtype=torch.float64)
            lo, hi = edges[:-1], edges[1:]
            speed = torch.clamp(s.v_max - s.a_max * lo, min=0.0)  # largest |v| on the cell
            turn = (s.r_max / s.v_max) * speed * (hi + ts)  # largest |v dtheta/dv0| on the cell
            out[i] = (torch.sqrt(1 + turn**2) * (hi - lo)).sum()
        return out

    def config(self) -> dict:
        return {"stop_tolerance": self.stop_tolerance, "s0_speed": self.s0_speed}


_ = math
