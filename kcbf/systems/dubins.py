"""Dubins car (paper Sec. V.A): x = [X, Y, v, theta], u = [a, r].

    X_dot = v cos(theta),  Y_dot = v sin(theta),  v_dot = a,  theta_dot = r.

With the input held constant over a step of length h the flow has a closed form, which is what the
zero-order-hold simulator uses (it reproduces the authors' recorded data to ~1e-13):

    v(h) = v + a h,  theta(h) = theta + r h,
    X(h) = X + int_0^h (v + a s) cos(theta + r s) ds,  Y(h) likewise with sin.

After every step the speed is saturated to |v| <= v_max.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kcbf.systems.base import ControlAffineSystem
from kcbf.systems.symmetry import Symmetry

_SMALL = 2e-2  # below this |r h| the closed forms cancel badly; the 4-term series is exact to ~1e-20 there


def _trig_integrals(w, xp=torch):
    """Return S1, C1, S2, C2 with w = r h, each shaped like w:
    S1 = sin w / w, C1 = (1 - cos w) / w, S2 = int_0^1 t cos(w t) dt, C2 = int_0^1 t sin(w t) dt.
    Series near w = 0 keep them accurate and differentiable.

    Args:
        w: (B,) a torch tensor with `xp=torch` (`DubinsCar.step`) or a numpy array with `xp=numpy`
            (`DubinsCar.step_np`); both modules run the same formulas in the same order, so the two agree to
            the bit.
        xp: the array module, `torch` or `numpy`.
    """
    small = xp.abs(w) < _SMALL
    ws = xp.where(small, 1.0, w)
    s, c = xp.sin(ws), xp.cos(ws)
    w2 = w * w
    S1 = xp.where(small, 1 - w2 / 6 * (1 - w2 / 20 * (1 - w2 / 42)), s / ws)
    C1 = xp.where(small, w / 2 * (1 - w2 / 12 * (1 - w2 / 30 * (1 - w2 / 56))), (1 - c) / ws)
    S2 = xp.where(small, 0.5 - w2 / 8 + w2 * w2 / 144 - w2**3 / 5760, (c + ws * s - 1) / ws**2)
    C2 = xp.where(small, w / 3 - w * w2 / 30 + w * w2 * w2 / 840 - w * w2**3 / 45360, (s - ws * c) / ws**2)
    return S1, C1, S2, C2


def _trig_integrals_one(w: float) -> tuple[float, float, float, float]:
    """`_trig_integrals` of one Python float (the closed loop's one-robot world step): the same formulas with
    a branch for the series; agrees with the array versions to rounding (powers as products here)."""
    w2 = w * w
    if abs(w) < _SMALL:
        return (1 - w2 / 6 * (1 - w2 / 20 * (1 - w2 / 42)),
                w / 2 * (1 - w2 / 12 * (1 - w2 / 30 * (1 - w2 / 56))),
                0.5 - w2 / 8 + w2 * w2 / 144 - w2 * w2 * w2 / 5760,
                w / 3 - w * w2 / 30 + w * w2 * w2 / 840 - w * w2 * w2 * w2 / 45360)
    s, c = math.sin(w), math.cos(w)
    return s / w, (1 - c) / w, (c + w * s - 1) / w2, (s - w * c) / w2


class DubinsCar(ControlAffineSystem):
    """Dubins car with acceleration and yaw-rate inputs and speed saturation (SPEC §2).

    Args:
        v_max: speed bound (m/s): `project` saturates |v| <= v_max after every step.
        a_max: acceleration bound (m/s^2): u_max[0].
        r_max: yaw-rate bound (rad/s): u_max[1].

    Raises:
        ValueError: a bound that is not a positive finite number (naming `system.<key>`).
    """

    name = "dubins"
    version = "1"
    n = 4
    m = 2
    state_names = ("X", "Y", "v", "theta")
    input_names = ("a", "r")
    position_coords = (0, 1)
    periodic_coords = {3: 2 * math.pi}  # the heading theta
    translation_coords = (0, 1)  # the backup flow ignores where the car is (and its heading: se2 below)

    def __init__(self, v_max: float = 0.15, a_max: float = 0.1, r_max: float = math.pi):
        for key, val in (("v_max", v_max), ("a_max", a_max), ("r_max", r_max)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"system.{key}: must be a positive finite number, got {val}")
        self.v_max, self.a_max, self.r_max = float(v_max), float(a_max), float(r_max)
        self._u_max = torch.tensor([self.a_max, self.r_max], dtype=torch.float64)

    @property
    def max_speed(self) -> float:
        return self.v_max

    @property
    def u_max(self) -> torch.Tensor:
        return self._u_max

    def f(self, x: torch.Tensor) -> torch.Tensor:
        v, th = x[:, 2], x[:, 3]
        z = torch.zeros_like(v)
        return torch.stack((v * torch.cos(th), v * torch.sin(th), z, z), dim=1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        G = x.new_zeros(x.shape[0], 4, 2)
        G[:, 2, 0] = 1.0
        G[:, 3, 1] = 1.0
        return G

    def g_np(self, x: np.ndarray) -> np.ndarray:
        G = np.zeros((x.shape[0], 4, 2))
        G[:, 2, 0] = 1.0
        G[:, 3, 1] = 1.0
        return G

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """Exact zero-order-hold step of length dt, then speed saturation. (B, 4), (B, 2) -> (B, 4)."""
        X, Y, v, th = x.unbind(1)
        a, r = u[:, 0], u[:, 1]
        S1, C1, S2, C2 = _trig_integrals(r * dt)
        c, s = torch.cos(th), torch.sin(th)
        ic = dt * (c * S1 - s * C1)  # int_0^h cos(th + r t) dt
        is_ = dt * (s * S1 + c * C1)  # int_0^h sin(th + r t) dt
        jc = dt**2 * (c * S2 - s * C2)  # int_0^h t cos(th + r t) dt
        js = dt**2 * (s * S2 + c * C2)
        Xn = X + v * ic + a * jc
        Yn = Y + v * is_ + a * js
        vn = v + a * dt
        thn = th + r * dt
        return self.project(torch.stack((Xn, Yn, vn, thn), dim=1))

    def step_np(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """`step` in numpy (the optional capability of `ControlAffineSystem`): (B, 4), (B, 2) float64 ->
        (B, 4), the same formulas; the closed-loop simulation uses it between control steps (one state: in
        Python floats, ~3x faster than the numpy calls on 1-element arrays, equal to rounding)."""
        if x.shape[0] == 1:
            try:
                return self._step_one(x[0].tolist(), u[0].tolist(), float(dt))
            except (OverflowError, ValueError):  # Python raises where numpy gives inf / NaN (sin of inf)
                pass
        X, Y, v, th = x.T
        a, r = u[:, 0], u[:, 1]
        S1, C1, S2, C2 = _trig_integrals(r * dt, np)
        c, s = np.cos(th), np.sin(th)
        ic = dt * (c * S1 - s * C1)
        is_ = dt * (s * S1 + c * C1)
        jc = dt**2 * (c * S2 - s * C2)
        js = dt**2 * (s * S2 + c * C2)
        out = np.empty(x.shape)
        out[:, 0] = X + v * ic + a * jc
        out[:, 1] = Y + v * is_ + a * js
        np.clip(v + a * dt, -self.v_max, self.v_max, out=out[:, 2])
        out[:, 3] = th + r * dt
        return out

    def _step_one(self, x: list[float], u: list[float], dt: float) -> np.ndarray:
        """`step_np` of one state, Python floats -> (1, 4)."""
        X, Y, v, th = x
        a, r = u
        S1, C1, S2, C2 = _trig_integrals_one(r * dt)
        c, s = math.cos(th), math.sin(th)
        h2 = dt * dt
        vm = self.v_max
        return np.array([[X + v * (dt * (c * S1 - s * C1)) + a * (h2 * (c * S2 - s * C2)),
                          Y + v * (dt * (s * S1 + c * C1)) + a * (h2 * (s * S2 + c * C2)),
                          min(max(v + a * dt, -vm), vm), th + r * dt]])

    def project(self, x: torch.Tensor) -> torch.Tensor:
        v = x[:, 2].clamp(-self.v_max, self.v_max)
        return torch.cat((x[:, :2], v[:, None], x[:, 3:]), dim=1)

    symmetry_kinds = ("auto", "se2", "translation", "none")

    def symmetry(self, kind: str = "auto") -> Symmetry:
        """Symmetries of the Dubins flow under any policy that ignores X, Y and theta (as the backup does).

        Args:
            kind: "se2" (translations and rotations; what "auto" gives), "translation" (X, Y only; theta
                periodic) or "none".

        Returns:
            The symmetry object for the bound's output (X, Y).
        """
        from kcbf.systems.symmetry import SE2Symmetry

        if kind in ("auto", "se2"):
            return SE2Symmetry(4, (0, 1), heading=3)
        return super().symmetry(kind)

    def handcrafted_dictionary(self, **kwargs):
        """The paper's 21 functions (`kcbf.dictionaries.polytrig.dubins_dictionary`)."""
        from kcbf.dictionaries.polytrig import dubins_dictionary

        if kwargs:
            raise ValueError(f"dictionary=handcrafted: the Dubins dictionary takes no options, got "
                             f"{sorted(kwargs)}")
        return dubins_dictionary()

    def config(self) -> dict:
        return {"v_max": self.v_max, "a_max": self.a_max, "r_max": self.r_max}
