"""The quadrotor's legacy PD landing controller (paper V.C, SPEC §3): it lands too fast on purpose.

The same structure as the hover backup (kcbf/backup/quadrotor.py: roll/pitch from the yaw-frame velocity
command error e_v, thrust u_z = e_v,z + V_hover / (c_phi c_theta), the same attitude PD and motor mixing,
voltages clamped to [0.5, 14.8]), with position terms, tracking the set point r_d = (0, 0, 0) with the
target velocity v_d = (0, 0, -2) m/s:

    e_v = Kp (Rz(-psi) (r_d - p)) + Kv (Rz(-psi) (v_d - v)),   Kp = (1, 1, 0.7),  Kv = (0.5, 0.5, 2).

SPEC gives the gains (Kpxy 1, Kpz 0.7, KpVxy 0.5, KpVz 2) and the target velocity, not the formula; this is
the reading in which the backup is the special case Kp = 0, Kv = (0.7, 0.7, 1), v_d = 0. In descent it settles
at v_z = -2 - (0.7 / 2) z, i.e. it reaches the ground at about 2 m/s.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numpy.typing import ArrayLike

from kcbf.backup.quadrotor import attitude_pd_voltages, yaw_frame
from kcbf.systems.quadrotor import Quadrotor


def _vec3(key: str, val) -> torch.Tensor:
    try:
        t = torch.as_tensor([float(v) for v in val], dtype=torch.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"scenario.legacy.{key}: expected three numbers, got {val!r}") from exc
    if t.shape != (3,) or not bool(torch.isfinite(t).all()):
        raise ValueError(f"scenario.legacy.{key}: expected three finite numbers, got {val!r}")
    return t


class LandingPD:
    """Legacy landing controller for one or many quadrotors.

    `policy(x)` is the batched torch law (B, 16) -> (B, 4); `legacy(t, x)` the numpy one (the legacy
    protocol of `kcbf.legacy`): x (16,) -> (4,) or (N, 16) -> (N, 4).

    Args:
        system: a `Quadrotor` (input bounds).
        target_position: r_d (m), world frame: one [x, y, z], or one per agent (N, 3).
        target_velocity: v_d (m/s), world frame.
        k_position_xy: Kpxy.
        k_position_z: Kpz.
        k_velocity_xy: KpVxy.
        k_velocity_z: KpVz.
        hover_voltage: as in `HoverPD`.
        k_attitude: as in `HoverPD`.
        k_rate: as in `HoverPD`.
        k_yaw_rate: as in `HoverPD`.

    Raises:
        ValueError: a system that is not a `Quadrotor`, targets that are not three finite numbers, a gain
            that is not a finite number >= 0.
    """

    def __init__(
        self,
        system: Quadrotor,
        target_position: ArrayLike = (0.0, 0.0, 0.0),
        target_velocity: ArrayLike = (0.0, 0.0, -2.0),
        k_position_xy: float = 1.0,
        k_position_z: float = 0.7,
        k_velocity_xy: float = 0.5,
        k_velocity_z: float = 2.0,
        hover_voltage: float = 7.58648,
        k_attitude: float = 10.0,
        k_rate: float = 1.0,
        k_yaw_rate: float = 2.0,
    ):
        if not isinstance(system, Quadrotor):
            raise ValueError(
                f"scenario.legacy: LandingPD flies a kcbf Quadrotor; the system is {system.name}: set "
                f"scenario.legacy._target_ to a controller for it"
            )
        self.system = system
        tp = np.asarray(target_position, dtype=object)
        if tp.ndim == 2:  # one target per agent (e.g. the two-quadrotor swap)
            rows = [_vec3(f"target_position[{i}]", r) for i, r in enumerate(target_position)]
            self.target_position = torch.stack(rows)
        else:
            self.target_position = _vec3("target_position", target_position)
        self.target_velocity = _vec3("target_velocity", target_velocity)
        gains = {
            "k_position_xy": k_position_xy,
            "k_position_z": k_position_z,
            "k_velocity_xy": k_velocity_xy,
            "k_velocity_z": k_velocity_z,
            "hover_voltage": hover_voltage,
            "k_attitude": k_attitude,
            "k_rate": k_rate,
            "k_yaw_rate": k_yaw_rate,
        }
        for key, val in gains.items():
            if (
                isinstance(val, bool)
                or not isinstance(val, (int, float))
                or not (math.isfinite(val) and val >= 0)
            ):
                raise ValueError(f"scenario.legacy.{key}: must be a finite number >= 0, got {val!r}")
            setattr(self, key, float(val))
        self._kp = torch.tensor(
            [self.k_position_xy, self.k_position_xy, self.k_position_z], dtype=torch.float64
        )
        self._kv = torch.tensor(
            [self.k_velocity_xy, self.k_velocity_xy, self.k_velocity_z], dtype=torch.float64
        )

    def policy(self, x: torch.Tensor) -> torch.Tensor:
        """The batched torch law.

        Args:
            x: (B, 16) states (B = N with per-agent targets).

        Returns:
            (B, 4) voltages inside [voltage_min, voltage_max].
        """
        tp = self.target_position.to(x)
        if tp.ndim == 2 and tp.shape[0] != x.shape[0]:
            raise ValueError(
                f"scenario.legacy.target_position: {tp.shape[0]} per-agent targets for {x.shape[0]} agents"
            )
        e_p = yaw_frame(x, tp - x[:, 0:3])
        e_v = yaw_frame(x, self.target_velocity.to(x) - x[:, 6:9])
        e = self._kp.to(x) * e_p + self._kv.to(x) * e_v
        return attitude_pd_voltages(
            self.system, x, e, self.hover_voltage, self.k_attitude, self.k_rate, self.k_yaw_rate
        )

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        """The legacy protocol (`kcbf.legacy`).

        Args:
            t: time (s; unused).
            x: (16,) state or (N, 16) states.

        Returns:
            (4,) or (N, 4) voltages.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (16,) or x.ndim > 2:
            raise ValueError(f"x: expected a quadrotor state (16,) or states (N, 16), got shape {x.shape}")
        with torch.no_grad():
            u = self.policy(torch.from_numpy(np.atleast_2d(x))).numpy()
        return u[0] if x.ndim == 1 else u

    def config(self) -> dict:
        return {
            "target_position": self.target_position.tolist(),
            "target_velocity": self.target_velocity.tolist(),
            "k_position_xy": self.k_position_xy,
            "k_position_z": self.k_position_z,
            "k_velocity_xy": self.k_velocity_xy,
            "k_velocity_z": self.k_velocity_z,
            "hover_voltage": self.hover_voltage,
            "k_attitude": self.k_attitude,
            "k_rate": self.k_rate,
            "k_yaw_rate": self.k_yaw_rate,
        }
