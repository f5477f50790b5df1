"""PD-to-hover backup for the quadrotor (SPEC §3) and the PD structure it shares with the legacy lander.

With vb = Rz(-psi) v (the velocity in the yaw frame) and a velocity command error e_v (yaw frame):

    roll_err = -e_vy - phi,   pitch_err = e_vx - theta,
    u_z = e_vz + V_hover / (c_phi c_theta),   V_hover = 7.58648 V (hover voltage of the motor model)
    u_roll = 10 roll_err - omega_1,   u_pitch = 10 pitch_err - omega_2,   u_yaw = -2 omega_3,
    V = [u_z - u_roll - u_pitch - u_yaw, u_z - u_roll + u_pitch + u_yaw,
         u_z + u_roll + u_pitch - u_yaw, u_z + u_roll - u_pitch + u_yaw]  clamped to [0.5, 14.8].

The backup (`HoverPD`) uses e_v = (-0.7 vb_x, -0.7 vb_y, -v_z): it brings velocity, roll and pitch to zero
(hover). S0 is the small ball ||(v, phi, theta)|| <= s0_radius: h^S = s0_radius^2 - ||v||^2 - phi^2 - theta^2.
Hover is only approached, never reached exactly, so the sampled flow has no absorbing state.

The closed loop is smooth except where a voltage saturates (the clamp) and is defined for |phi|, |theta| <
pi/2 (the feed-forward 1/(c_phi c_theta), T(eta) and the paper's dictionary); that is `certified_region`.
No certified flow gain is known (`flow_gain` returns None): the error bound estimates gains from true
sensitivities and flags them as estimates.

`terminate` ends a recorded trajectory at ground contact, z <= land_altitude (0.05 m, as the authors' newer
data): the backup loop is not the physics of a landed vehicle, and the ground effect's gamma(z) diverges
at z = r/4 = 0.025 m. `kcbf.data.collect_backup_data` keeps the samples up to and including the first one
at which it fires.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.backup.quadrotor_flow import backup_flow_sensitivity, continuous_flow_sensitivity
from kcbf.systems.quadrotor import Quadrotor


def yaw_frame(x: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """Rz(-psi) vec for world vectors vec (B, 3) at states x (B, 16) -> (B, 3)."""
    ps = x[:, 5]
    c, s = ps.cos(), ps.sin()
    return torch.stack((c * vec[:, 0] + s * vec[:, 1], -s * vec[:, 0] + c * vec[:, 1], vec[:, 2]), dim=1)


def attitude_pd_voltages(
    system: Quadrotor,
    x: torch.Tensor,
    e_v: torch.Tensor,
    hover_voltage: float,
    k_attitude: float = 10.0,
    k_rate: float = 1.0,
    k_yaw_rate: float = 2.0,
) -> torch.Tensor:
    """The PD structure shared by the backup and the legacy controller (module docstring).

    x: (B, 16); e_v: (B, 3) velocity command error in the yaw frame -> clamped voltages (B, 4).
    """
    ph, th = x[:, 3], x[:, 4]
    w1, w2, w3 = x[:, 9], x[:, 10], x[:, 11]
    roll_err = -e_v[:, 1] - ph
    pitch_err = e_v[:, 0] - th
    u_z = e_v[:, 2] + hover_voltage / (ph.cos() * th.cos())
    u_r = k_attitude * roll_err - k_rate * w1
    u_p = k_attitude * pitch_err - k_rate * w2
    u_y = -k_yaw_rate * w3
    V = torch.stack(
        (u_z - u_r - u_p - u_y, u_z - u_r + u_p + u_y, u_z + u_r + u_p - u_y, u_z + u_r - u_p + u_y), dim=1
    )
    return torch.clamp(V, system.voltage_min, system.voltage_max)


# motor mixing V = _MIX @ (u_z, u_roll, u_pitch, u_yaw)
_MIX = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, 1.0, -1.0],
                 [1.0, 1.0, -1.0, 1.0]])
MOTOR_MIX = _MIX  # public: the same mixer, e.g. for the landing filter's torque-weighted QP


@functools.lru_cache(maxsize=64)
def _pd_jacobian_constants(k_attitude: float, k_rate: float,
                           k_yaw_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(4, 3) map of d e_v into dV and the constant part (4, 16) of dV for `attitude_pd_voltages_np`."""
    M3 = np.array([[0.0, 0.0, 1.0], [0.0, -k_attitude, 0.0], [k_attitude, 0.0, 0.0], [0.0, 0.0, 0.0]])
    C = np.zeros((4, 16))  # d (u_z, u_r, u_p, u_y) / dx, constant part
    C[1, 3], C[1, 9] = -k_attitude, -k_rate
    C[2, 4], C[2, 10] = -k_attitude, -k_rate
    C[3, 11] = -k_yaw_rate
    out = (_MIX @ M3, _MIX @ C)
    for a in out:
        a.setflags(write=False)
    return out


def attitude_pd_voltages_np(
    system: Quadrotor,
    x: np.ndarray,
    e_v: np.ndarray,
    hover_voltage: float,
    k_attitude: float = 10.0,
    k_rate: float = 1.0,
    k_yaw_rate: float = 2.0,
    de_v: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """`attitude_pd_voltages` in numpy (no input checks: callers check), optionally with its Jacobian.

    Args:
        x: (B, 16) float64 states; e_v: (B, 3) velocity command error in the yaw frame.
        de_v: (B, 3, 16) d e_v / dx, or None.

    Returns:
        The clamped voltages V (B, 4); with `de_v`, (V, dV/dx (B, 4, 16)), whose rows are zero where the
        voltage saturates (outside [voltage_min, voltage_max]; at the bounds the derivative is kept, as
        torch.clamp's gradient).
    """
    ph, th = x[:, 3], x[:, 4]
    cph, cth = np.cos(ph), np.cos(th)
    roll_err = -e_v[:, 1] - ph
    pitch_err = e_v[:, 0] - th
    ff = hover_voltage / (cph * cth)
    U = np.empty((x.shape[0], 4))
    np.add(e_v[:, 2], ff, out=U[:, 0])
    U[:, 1] = k_attitude * roll_err - k_rate * x[:, 9]
    U[:, 2] = k_attitude * pitch_err - k_rate * x[:, 10]
    np.multiply(x[:, 11], -k_yaw_rate, out=U[:, 3])
    V = U @ _MIX.T
    Vc = np.clip(V, system.voltage_min, system.voltage_max)
    if de_v is None:
        return Vc
    MM, C = _pd_jacobian_constants(float(k_attitude), float(k_rate), float(k_yaw_rate))
    dV = MM @ de_v
    dV += C
    # d ff / d(phi, theta) = ff (tan phi, tan theta), entering u_z (mixing column 0 is all ones)
    dff = np.empty((x.shape[0], 1, 2))
    np.multiply(ff, np.tan(ph), out=dff[:, 0, 0])
    np.multiply(ff, np.tan(th), out=dff[:, 0, 1])
    dV[:, :, 3:5] += dff
    dV *= ((V >= system.voltage_min) & (V <= system.voltage_max))[:, :, None]
    return Vc, dV


def _positive(key: str, val) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val > 0):
        raise ValueError(f"backup.{key}: must be a positive finite number, got {val!r}")
    return float(val)


class HoverPD(BackupPolicy):
    """PD to hover (SPEC §3). Gains are constructor arguments with the authors' values as defaults.

    Args:
        system: a `Quadrotor`.
        hover_voltage: feed-forward voltage (V) divided by c_phi c_theta (7.58648: the motor model's hover).
        k_velocity_xy: k_xy of the velocity error e_v = (-k_xy vb_x, -k_xy vb_y, -k_z v_z).
        k_velocity_z: k_z of e_v.
        k_attitude: attitude P gain.
        k_rate: body-rate D gain.
        k_yaw_rate: yaw-rate damping.
        s0_radius: radius of S0 in (v, phi, theta) (m/s and rad mixed, as the paper's "small ball"), 0.1.
        land_altitude: `terminate` fires at z <= land_altitude (m); None disables it.

    Raises:
        ValueError: a system that is not a `Quadrotor`, a gain that is not positive and finite.
    """

    name = "hover_pd"

    def __init__(self, system: Quadrotor, hover_voltage: float = 7.58648, k_velocity_xy: float = 0.7,
                 k_velocity_z: float = 1.0, k_attitude: float = 10.0, k_rate: float = 1.0,
                 k_yaw_rate: float = 2.0, s0_radius: float = 0.1, land_altitude: float | None = 0.05):
        if not isinstance(system, Quadrotor):
            raise ValueError("backup.name=hover_pd needs system=quadrotor")
        super().__init__(system)
        self.hover_voltage = _positive("hover_voltage", hover_voltage)
        self.k_velocity_xy = _positive("k_velocity_xy", k_velocity_xy)
        self.k_velocity_z = _positive("k_velocity_z", k_velocity_z)
        self.k_attitude = _positive("k_attitude", k_attitude)
        self.k_rate = _positive("k_rate", k_rate)
        self.k_yaw_rate = _positive("k_yaw_rate", k_yaw_rate)
        self.s0_radius = _positive("s0_radius", s0_radius)
        if land_altitude is not None and (isinstance(land_altitude, bool) or not isinstance(
                land_altitude, (int, float)) or not math.isfinite(land_altitude)):
            raise ValueError(f"backup.land_altitude: must be a finite number or null, got {land_altitude!r}")
        self.land_altitude = None if land_altitude is None else float(land_altitude)
        self._velocity_gain = torch.tensor([self.k_velocity_xy, self.k_velocity_xy, self.k_velocity_z],
                                           dtype=torch.float64)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        e_v = -self._velocity_gain.to(x) * yaw_frame(x, x[:, 6:9])  # (-0.7 vb_x, -0.7 vb_y, -v_z)
        return attitude_pd_voltages(self.system, x, e_v, self.hover_voltage, self.k_attitude, self.k_rate,
                                    self.k_yaw_rate)

    def _check_np(self, x) -> np.ndarray:
        if not isinstance(x, np.ndarray) or x.dtype != np.float64 or x.ndim != 2 or x.shape[1] != 16 \
                or x.shape[0] == 0:
            got = f"{type(x).__name__} {getattr(x, 'dtype', '')} {tuple(getattr(x, 'shape', ()))}"
            raise ValueError(f"hover_pd: x must be a float64 numpy array of shape (B, 16), got {got}")
        if not np.isfinite(x).all():
            raise ValueError("hover_pd: x contains NaN or inf")
        return x

    def _error_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """e_v (B, 3) and the yaw-frame velocity vb (B, 2) with (cos psi, sin psi) (B, 2)."""
        ps = x[:, 5]
        cs = np.empty((x.shape[0], 2))
        np.cos(ps, out=cs[:, 0])
        np.sin(ps, out=cs[:, 1])
        c, s = cs[:, 0], cs[:, 1]
        vx, vy = x[:, 6], x[:, 7]
        e_v = np.empty((x.shape[0], 3))
        e_v[:, 0] = c * vx + s * vy  # vb_x
        e_v[:, 1] = -s * vx + c * vy  # vb_y
        vb = e_v[:, :2].copy()
        e_v[:, :2] *= -self.k_velocity_xy
        np.multiply(x[:, 8], -self.k_velocity_z, out=e_v[:, 2])
        return e_v, vb, cs

    def pi_np(self, x: np.ndarray) -> np.ndarray:
        """`__call__` in numpy: (B, 16) float64 -> clamped voltages (B, 4).

        Raises:
            ValueError: wrong type, dtype or shape, non-finite entries.
        """
        x = self._check_np(x)
        e_v = self._error_np(x)[0]
        return attitude_pd_voltages_np(self.system, x, e_v, self.hover_voltage, self.k_attitude, self.k_rate,
                                       self.k_yaw_rate)

    def pi_and_jacobian_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pi(x) (B, 4) and d pi / dx (B, 4, 16) (rows of saturated voltages are zero). x: (B, 16) float64.

        Raises:
            ValueError: wrong type, dtype or shape, non-finite entries.
        """
        x = self._check_np(x)
        e_v, vb, cs = self._error_np(x)
        kxy = self.k_velocity_xy
        de_v = np.zeros((x.shape[0], 3, 16))
        # vb_x = c vx + s vy, vb_y = -s vx + c vy: d/dpsi = (vb_y, -vb_x), d/d(vx, vy) = (c, s), (-s, c)
        np.multiply(vb[:, 1], -kxy, out=de_v[:, 0, 5])
        np.multiply(vb[:, 0], kxy, out=de_v[:, 1, 5])
        np.multiply(cs, -kxy, out=de_v[:, 0, 6:8])
        np.multiply(cs[:, 1], kxy, out=de_v[:, 1, 6])
        np.multiply(cs[:, 0], -kxy, out=de_v[:, 1, 7])
        de_v[:, 2, 8] = -self.k_velocity_z
        return attitude_pd_voltages_np(self.system, x, e_v, self.hover_voltage, self.k_attitude, self.k_rate,
                                       self.k_yaw_rate, de_v=de_v)

    # ---- capabilities (`BackupPolicy`) ---------------------------------------------------------------------
    def input_patterns(self) -> np.ndarray:
        """The PD mixer's columns / 2, (4, 4) orthonormal: voltage patterns of collective thrust, roll, pitch
        and yaw torque (V = MOTOR_MIX @ (u_z, u_roll, u_pitch, u_yaw)), collective first."""
        return 0.5 * MOTOR_MIX

    # exact flow sensitivities, kcbf/backup/quadrotor_flow.py
    def flow_sensitivity_np(self, x0: np.ndarray, ts: float, Ts: float, K: int,
                            scheme: str = "richardson") -> tuple[np.ndarray, np.ndarray]:
        """The sampled zero-order-hold backup flow on `self.system` (ground effect as configured, no thrust
        noise) and its exact derivative (`kcbf.backup.quadrotor_flow.backup_flow_sensitivity`).

        Args:
            x0: (B, 16) float64 initial states.
            ts: inner (hold) step (s).
            Ts: sample period (s), an integer multiple of ts.
            K: number of predicted samples.
            scheme: "richardson" (`Quadrotor.step` exactly) or "rk4" (one plain RK4 step per ts).

        Returns:
            xs (B, K+1, 16) and S (B, K+1, 16, 16), S[:, k] = d x_k / d x0.
        """
        return backup_flow_sensitivity(self.system, self, x0, ts, Ts, K, scheme=scheme)

    def continuous_flow_sensitivity_np(self, system: Quadrotor, x0: np.ndarray, Ts: float, K: int,
                                       substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """The continuous-time closed loop of the nominal `system` (its ground effect ignored) under this
        policy and its sensitivity, by RK4 (`kcbf.backup.quadrotor_flow.continuous_flow_sensitivity`).

        Args:
            system: a `Quadrotor` (e.g. the nominal model of the world this policy was built for).
            x0: (B, 16) float64 initial states.
            Ts: sample period (s).
            K: number of predicted samples.
            substeps: RK4 steps per Ts.

        Returns:
            xs (B, K+1, 16) and Q (B, K+1, 16, 16), Q[:, k] = d x_k / d x0.
        """
        return continuous_flow_sensitivity(system, self, x0, Ts, K, substeps=substeps)

    def terminal_barrier(self, x: torch.Tensor):
        """h^S = s0_radius^2 - ||v||^2 - phi^2 - theta^2 and its gradient, (B,) and (B, 16)."""
        sel = [3, 4, 6, 7, 8]
        y = x[:, sel]
        grad = torch.zeros_like(x)
        grad[:, sel] = -2 * y
        return self.s0_radius**2 - (y * y).sum(1), grad

    def certified_region(self, x: torch.Tensor) -> torch.Tensor:
        """|phi| < pi/2 and |theta| < pi/2 (where the closed loop and the dictionaries are defined)."""
        half = math.pi / 2
        return (x[:, 3].abs() < half) & (x[:, 4].abs() < half) & torch.isfinite(x).all(dim=1)

    def terminal_barrier_np(self, x: np.ndarray):
        sel = [3, 4, 6, 7, 8]
        y = x[:, sel]
        grad = np.zeros_like(x)
        grad[:, sel] = -2 * y
        return self.s0_radius**2 - (y * y).sum(1), grad

    def certified_region_np(self, x: np.ndarray) -> np.ndarray:
        half = math.pi / 2
        return (np.abs(x[:, 3]) < half) & (np.abs(x[:, 4]) < half) & np.isfinite(x).all(axis=1)

    def terminate(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 16) -> (B,) bool: ground contact, z <= land_altitude (all False when land_altitude is None)."""
        if self.land_altitude is None:
            return torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        return x[:, 2] <= self.land_altitude

    def config(self) -> dict:
        return {
            "hover_voltage": self.hover_voltage,
            "k_velocity_xy": self.k_velocity_xy,
            "k_velocity_z": self.k_velocity_z,
            "k_attitude": self.k_attitude,
            "k_rate": self.k_rate,
            "k_yaw_rate": self.k_yaw_rate,
            "s0_radius": self.s0_radius,
            "land_altitude": self.land_altitude,
        }
