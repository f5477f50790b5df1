"""Quadrotor with first-order motor dynamics (paper V.C, SPEC §3); optional ground effect and thrust noise.

State (n = 16, the authors' order): x = [p (x, y, z), eta = (phi, theta, psi) Z-Y-X Euler angles,
v world-frame velocity, omega body rates (p, q, r), Omega rotor speeds (4)]. Input (m = 4): motor voltages
V in [0.5, 14.8].

    p_dot     = v
    eta_dot   = T(eta) omega,
                T = [1, s_phi t_theta, c_phi t_theta; 0, c_phi, -s_phi; 0, s_phi / c_theta, c_phi / c_theta]
    v_dot     = (k_f sum W_i / m) b3 - g e3 + d / m,         b3 = R e3, R = Rz(psi) Ry(theta) Rx(phi)
    omega_dot = J^-1 (tau - omega x J omega),
                tau = (l k_f (-W1 - W2 + W3 + W4), l k_f (-W1 + W2 + W3 - W4), k_t (-W1 + W2 - W3 + W4))
    Omega_dot = ((V - Omega / K_v) / (K_v R_m) - k_t W) / (J_rot + J_prop),     W_i = Omega_i^2

with rotors at (l, -l), (-l, -l), (-l, l), (l, l), l = D / (2 sqrt 2). The motor model is affine in V, so the
system is control affine: g(x) is zero except g[12 + i, i] = 1 / (K_v R_m (J_rot + J_prop)).

`f`, `g` and `xdot` are the NOMINAL model (what a model-based filter knows). `step` is the WORLD simulator:
with `ground_effect=True` it adds the unmodelled force d = b3 k_f sum(W) (gamma(z) - 1), gamma the thrust
amplification of SPEC §3 (singular at z = r/4; it is evaluated at max(z, ground_effect_min_z), see below),
and with `thrust_noise > 0` a random acceleration along b3 of standard deviation thrust_noise * max(0, 1 - z)
(m/s^2; piecewise constant, redrawn every `noise_hold` seconds; a seeded `torch.Generator`, so `step` is then
stateful: call `reset_noise` to restart the process).

Integration: `step(x, u, dt)` holds u and integrates with Richardson-extrapolated RK4 substeps no longer
than `integration_step` (default 1e-3 s, the authors' inner step). Their recorded data are the exact
zero-order-hold flow (to ~1e-12, checked against DOP853 at tolerance 1e-13); re-simulating them from their
first rows matches to ~5e-9 (rotor speeds, |Omega| ~ 500 rad/s; ~1e-11 elsewhere; docs/landing.md compares
it with plain RK4).

Symmetries (`symmetry`): the backup (kcbf/backup/quadrotor.py) sees only v through Rz(-psi) v, eta, omega and
Omega, the ground effect and the noise scale only z. So the closed loop commutes with translations in x, y
(always), in z (only without ground effect) and with rotations about the vertical axis (yaw psi shifted,
positions and velocities rotated). The error bound's symmetry classes (kcbf/systems/symmetry.py) measure
distances in raw coordinates, so the yaw symmetry (which rotates the velocity) cannot be used with them; the
kinds offered here are the ones that are correct with those classes (see `symmetry`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kcbf.systems.base import ControlAffineSystem
from kcbf.systems.symmetry import Symmetry


def _real(key: str, val, minimum: float | None = 0.0, strict: bool = True) -> float:
    """A finite real config value (> minimum, or >= it when not strict); ValueError naming `system.<key>`."""
    ok = not isinstance(val, bool) and isinstance(val, (int, float)) and math.isfinite(val)
    if ok and minimum is not None:
        ok = val > minimum if strict else val >= minimum
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        raise ValueError(f"system.{key}: must be a finite number{bound}, got {val!r}")
    return float(val)


class Quadrotor(ControlAffineSystem):
    """16-state quadrotor of SPEC §3. Every constant is a constructor argument (SI units).

    Args:
        mass: m (kg).
        gravity: g (m/s^2).
        inertia: (Jx, Jy, Jz) body inertia diagonal (kg m^2).
        prop_diagonal: D, prop-to-prop diagonal (m); arm offset l = D / (2 sqrt 2).
        k_f: thrust coefficient (N/(rad/s)^2).
        k_t: drag-torque coefficient (N m/(rad/s)^2).
        K_v: motor constant ((rad/s)/V).
        motor_resistance: winding resistance R_m (Ohm).
        J_rot: rotor inertia (kg m^2).
        J_prop: propeller inertia (kg m^2).
        voltage_min: lower input bound (V).
        voltage_max: upper input bound (V).
        ground_effect: add the ground-effect force in `step` (world simulator only).
        rotor_radius: r of gamma(z) (m).
        ground_effect_side: dd of gamma(z) (m); gamma also uses D = prop_diagonal.
        ground_effect_min_z: gamma is evaluated at max(z, this) (m). gamma has a pole at z = r/4 = 0.025 m;
            the authors stop at z <= 0.05 m and the ground barrier of the landing scenario sits at 0.04 m, so
            the default 0.04 keeps the model exact down to the barrier and finite (gamma <= 1.69) below it.
        thrust_noise: standard deviation (m/s^2) of a random acceleration along b3 at z = 0, scaled by
            max(0, 1 - z); 0 = off. The authors' value is 0.05 (SPEC: max(0, 1 - z) N(0, 0.05^2)).
        noise_hold: the noise is piecewise constant, redrawn every noise_hold seconds of simulated time (s).
            0.01 (= Ts) reproduces the authors' ground-effect data: their one-step residuals have
            dz / dv_z = Ts / 2 (held over a sample) and std(dv_z) / (1 - z) = 4.6e-4 m/s per sample
            (~0.05 Ts).
        noise_seed: seed of the noise generator (`reset_noise` restarts it).
        max_speed: assumed bound on ||v|| (m/s) over the operating envelope, for the filter's inter-sample
            margin (max_speed * Ts / 2). Not enforced by the dynamics: the data box has ||v|| <= sqrt 3 and
            the legacy landing controller targets 2 m/s descent, so 3 m/s is the default.
        integration_step: longest (extrapolated) RK4 substep of `step` (s).

    Raises:
        ValueError: a constant that is not a finite number in its range (naming `system.<key>`).
    """

    name = "quadrotor"
    version = "1"
    n = 16
    m = 4
    state_names = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "omega_x", "omega_y", "omega_z",
                   "Omega1", "Omega2", "Omega3", "Omega4")
    input_names = ("V1", "V2", "V3", "V4")
    position_coords = (0, 1, 2)
    translation_coords = (0, 1)  # horizontal shifts (the ground effect depends on z)
    prediction_frames = {"yaw": {"position": (0, 1), "velocity": (6, 7), "yaw": 5}}  # kcbf.koopman.frame

    def __init__(self, mass: float = 2.424, gravity: float = 9.80665,
                 inertia: tuple[float, float, float] | list[float] = (0.026644, 0.029230, 0.046516),
                 prop_diagonal: float = 0.6, k_f: float = 2.4e-5, k_t: float = 4.5e-7,
                 K_v: float = 1 / 0.0136, motor_resistance: float = 0.1, J_rot: float = 3.5e-5,
                 J_prop: float = 3.5e-5, voltage_min: float = 0.5, voltage_max: float = 14.8,
                 ground_effect: bool = False, rotor_radius: float = 0.1, ground_effect_side: float = 0.424264,
                 ground_effect_min_z: float = 0.04, thrust_noise: float = 0.0, noise_hold: float = 0.01,
                 noise_seed: int = 0, max_speed: float = 3.0, integration_step: float = 1e-3):
        for key, val in (("mass", mass), ("gravity", gravity), ("prop_diagonal", prop_diagonal), ("k_f", k_f),
                         ("k_t", k_t), ("K_v", K_v), ("motor_resistance", motor_resistance), ("J_rot", J_rot),
                         ("J_prop", J_prop), ("rotor_radius", rotor_radius),
                         ("ground_effect_side", ground_effect_side), ("noise_hold", noise_hold),
                         ("integration_step", integration_step)):
            setattr(self, key, _real(key, val))
        self._max_speed = _real("max_speed", max_speed)
        try:
            inertia = tuple(_real("inertia", v) for v in inertia)
        except TypeError as exc:
            raise ValueError(f"system.inertia: expected three positive numbers, got {inertia!r}") from exc
        if len(inertia) != 3:
            raise ValueError(f"system.inertia: expected three positive numbers, got {inertia!r}")
        self.inertia = inertia
        self.voltage_min = _real("voltage_min", voltage_min, None)
        self.voltage_max = _real("voltage_max", voltage_max, self.voltage_min)
        if not isinstance(ground_effect, bool):
            raise ValueError(f"system.ground_effect: must be true or false, got {ground_effect!r}")
        self.ground_effect = ground_effect
        # gamma has its pole at z = r / 4
        self.ground_effect_min_z = _real("ground_effect_min_z", ground_effect_min_z, self.rotor_radius / 4)
        self.thrust_noise = _real("thrust_noise", thrust_noise, 0.0, strict=False)
        if isinstance(noise_seed, bool) or not isinstance(noise_seed, int):
            raise ValueError(f"system.noise_seed: must be an integer, got {noise_seed!r}")
        self.noise_seed = noise_seed
        self._generator = torch.Generator().manual_seed(noise_seed) if self.thrust_noise > 0 else None
        self._noise_xi: torch.Tensor | None = None
        self._noise_age = 0.0

        self.arm = self.prop_diagonal / (2 * math.sqrt(2))
        self.rotor_inertia = self.J_rot + self.J_prop
        self.input_gain = 1.0 / (self.K_v * self.motor_resistance * self.rotor_inertia)  # dOmega/dt per volt
        self.hover_speed = math.sqrt(self.mass * self.gravity / (4 * self.k_f))  # 497.61 rad/s
        self.hover_voltage = (
            self.hover_speed / self.K_v + self.K_v * self.motor_resistance * self.k_t * self.hover_speed**2
        )
        Jx, Jy, Jz = self.inertia
        lk = self.arm * self.k_f
        kz = self.k_t / Jz
        self._torque_map = torch.tensor([[-lk / Jx, -lk / Jy, -kz], [-lk / Jx, lk / Jy, kz],
                                         [lk / Jx, lk / Jy, -kz], [lk / Jx, -lk / Jy, kz]],
                                        dtype=torch.float64)  # (4, 3): J^-1 tau = W @ this
        self._gyro = torch.tensor([(Jz - Jy) / Jx, (Jx - Jz) / Jy, (Jy - Jx) / Jz], dtype=torch.float64)
        self._motor_lin = 1.0 / (self.K_v**2 * self.motor_resistance * self.rotor_inertia)
        self._motor_quad = self.k_t / self.rotor_inertia
        self._u_min = torch.full((4,), self.voltage_min, dtype=torch.float64)
        self._u_max = torch.full((4,), self.voltage_max, dtype=torch.float64)

    # ---- contract ----------------------------------------------------------------------------------------
    @property
    def max_speed(self) -> float:
        """Assumed bound on ||v|| (config value `max_speed`, see the class docstring)."""
        return self._max_speed

    @property
    def max_acceleration(self) -> float:
        """A bound on ||dv/dt|| of the quadrotor world: rotor speeds below the motor's equilibrium at full
        voltage (from any start below it), thrust amplified by at most gamma(ground_effect_min_z), plus g."""
        a, b = self.k_t, 1.0 / (self.K_v**2 * self.motor_resistance)
        c = -self.voltage_max / (self.K_v * self.motor_resistance)
        om = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)  # k_t W + Omega / (K_v^2 R) = V / (K_v R)
        om = max(om, 600.0)
        gamma = 1.0
        if self.ground_effect:
            z = torch.tensor([self.ground_effect_min_z], dtype=torch.float64)
            gamma = float(self.ground_effect_gain(z))
        return 4 * self.k_f * om**2 * gamma / self.mass + self.gravity

    @property
    def u_min(self) -> torch.Tensor:
        return self._u_min

    @property
    def u_max(self) -> torch.Tensor:
        return self._u_max

    def body_z(self, x: torch.Tensor) -> torch.Tensor:
        """b3 = R e3, the thrust direction in the world frame. (B, 16) -> (B, 3)."""
        ph, th, ps = x[:, 3], x[:, 4], x[:, 5]
        cph, sph, cth, sth, cps, sps = ph.cos(), ph.sin(), th.cos(), th.sin(), ps.cos(), ps.sin()
        return torch.stack((cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph), dim=1)

    def _rates(self, x: torch.Tensor, u: torch.Tensor | None, extra_thrust: torch.Tensor | None
               ) -> torch.Tensor:
        """x_dot of the nominal model with input u (None: zero) and an extra force along b3 (N, (B,) or None).

        Written with few tensor operations: per-op overhead dominates at the batch sizes of the simulator."""
        ang = x[:, 3:6]
        c, s = ang.cos(), ang.sin()
        cph, cth, cps = c.unbind(1)
        sph, sth, sps = s.unbind(1)
        w1, w2, w3 = x[:, 9:12].unbind(1)
        Om = x[:, 12:16]
        W = Om * Om
        a = sph * w2 + cph * w3
        sec = 1.0 / cth
        eta_dot = torch.stack((w1 + sth * sec * a, cph * w2 - sph * w3, a * sec), dim=1)
        thrust = W.sum(1) * (self.k_f / self.mass)
        if extra_thrust is not None:
            thrust = thrust + extra_thrust / self.mass
        sc = sth * cph
        v_dot = torch.stack((thrust * (cps * sc + sps * sph), thrust * (sps * sc - cps * sph),
                             thrust * (cth * cph) - self.gravity), dim=1)
        # J^-1 tau = W @ (tau map / J);  J^-1 (omega x J omega) = gyro * (w2 w3, w1 w3, w1 w2)
        w_dot = W @ self._torque_map - self._gyro * torch.stack((w2 * w3, w1 * w3, w1 * w2), dim=1)
        Om_dot = -self._motor_lin * Om - self._motor_quad * W
        if u is not None:
            Om_dot = Om_dot + self.input_gain * u
        return torch.cat((x[:, 6:9], eta_dot, v_dot, w_dot, Om_dot), dim=1)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Nominal drift (no ground effect). (B, 16) -> (B, 16)."""
        return self._rates(x, None, None)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix (B, 16, 4): zero except g[:, 12 + i, i] = 1 / (K_v R_m (J_rot + J_prop))."""
        eye = torch.eye(4, dtype=x.dtype, device=x.device) * self.input_gain
        G = torch.cat((torch.zeros(12, 4, dtype=x.dtype, device=x.device), eye), dim=0)
        return G.expand(x.shape[0], 16, 4).clone()

    def g_np(self, x: np.ndarray) -> np.ndarray:
        G = np.zeros((x.shape[0], 16, 4))
        G[:, 12:16, :] = np.eye(4) * self.input_gain
        return G

    def xdot(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Nominal vector field f(x) + g(x) u (no ground effect, no noise). (B, 16), (B, 4) -> (B, 16)."""
        return self._rates(x, u, None)

    def xdot_np(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """`xdot` in numpy, `kcbf.systems.quadrotor_np.rates_np` (which checks shapes, dtypes and
        finiteness): (B, 16), (B, 4) float64 -> (B, 16)."""
        from kcbf.systems.quadrotor_np import rates_np  # that module imports this one

        return rates_np(self, x, u)

    # ---- world ---------------------------------------------------------------------------------------------
    def ground_effect_gain(self, z: torch.Tensor) -> torch.Tensor:
        """gamma(z) of SPEC §3 (thrust amplification) at max(z, ground_effect_min_z). (B,) -> (B,)."""
        z = torch.clamp(z, min=self.ground_effect_min_z)
        r2, dd2, D2 = self.rotor_radius**2, self.ground_effect_side**2, self.prop_diagonal**2
        z2 = 4 * z * z
        den = (1 - (self.rotor_radius / (4 * z)) ** 2 - r2 * z / (dd2 + z2) ** 1.5
               - 0.5 * r2 * z / (2 * dd2 + z2) ** 1.5 - 2 * r2 * z / (D2 + z2) ** 1.5)
        return 1.0 / den

    def _extra_thrust(self, x: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor | None:
        """Unmodelled force along b3 (N): ground effect k_f sum W (gamma - 1) plus the held noise draw."""
        out = None
        if self.ground_effect:
            W = x[:, 12:16] * x[:, 12:16]
            out = self.k_f * W.sum(1) * (self.ground_effect_gain(x[:, 2]) - 1)
        if noise is not None:
            out = noise if out is None else out + noise
        return out

    def disturbance(self, x: torch.Tensor) -> torch.Tensor:
        """The ground-effect force d (world frame, N) that `step` adds when `ground_effect` is on, else 0.
        (B, 16) -> (B, 3)."""
        extra = self._extra_thrust(x, None)
        if extra is None:
            return torch.zeros(x.shape[0], 3, dtype=x.dtype, device=x.device)
        return extra[:, None] * self.body_z(x)

    def world_xdot(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Vector field of the world simulator without noise: nominal + ground effect (when on)."""
        return self._rates(x, u, self._extra_thrust(x, None))

    def draw_noise(self, x: torch.Tensor, dt: float) -> torch.Tensor | None:
        """Noise force along b3 for the next step: m thrust_noise max(0, 1 - z) xi.

        xi ~ N(0, 1) per state is redrawn every `noise_hold` seconds of simulated time (and whenever the batch
        size changes) and held in between.

        Args:
            x: (B, 16) states.
            dt: length of the coming step (s).

        Returns:
            (B,) forces (N), or None without noise (`thrust_noise` = 0).
        """
        if self.thrust_noise <= 0:
            return None
        B = x.shape[0]
        xi = self._noise_xi
        if xi is None or xi.shape[0] != B or self._noise_age >= self.noise_hold * (1 - 1e-9):
            self._noise_xi = torch.randn(B, generator=self._generator, dtype=torch.float64)
            self._noise_age = 0.0
        self._noise_age += dt
        return (self.mass * self.thrust_noise) * torch.clamp(1 - x[:, 2], min=0.0) * self._noise_xi.to(x)

    def reset_noise(self, seed: int | None = None) -> None:
        """Restart the noise process (generator at `noise_seed` unless a seed is given, next step redraws)."""
        if self._generator is not None:
            self._generator.manual_seed(self.noise_seed if seed is None else int(seed))
        self._noise_xi, self._noise_age = None, 0.0

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float, noise: bool = True) -> torch.Tensor:
        """World step of length dt with u held, ground effect and noise as configured.

        Substeps of length h <= `integration_step`, each a classical RK4 step of h extrapolated with two RK4
        steps of h/2 (local Richardson extrapolation, y = y2 + (y2 - y1) / 15: fifth order, 11 evaluations,
        the first stage being shared). The noise draw is held over the step and redrawn every `noise_hold`.

        Args:
            x: (B, 16) states (also `kcbf.bounds.intervals.Interval`s with `noise=False`).
            u: (B, 4) voltages, held over the step.
            dt: step length (s).
            noise: False steps with the noise off whatever `thrust_noise` is, without drawing (the noise
                process is left as it was): the clean world step, the one `world_step_np` computes.

        Returns:
            (B, 16) states after dt.
        """
        n_sub = max(1, math.ceil(dt / self.integration_step - 1e-9))
        h = dt / n_sub
        force = self.draw_noise(x, dt) if noise else None
        if not self.ground_effect and force is None:
            rates = lambda y: self._rates(y, u, None)  # noqa: E731
        else:
            rates = lambda y: self._rates(y, u, self._extra_thrust(y, force))  # noqa: E731
        for _ in range(n_sub):
            k1 = rates(x)
            coarse = _rk4(rates, x, h, k1)
            half = _rk4(rates, x, 0.5 * h, k1)
            fine = _rk4(rates, half, 0.5 * h, rates(half))
            x = fine + (fine - coarse) / 15.0
        return x

    def step_np(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """`step` in numpy (the `ControlAffineSystem.step_np` capability): `kcbf.systems.quadrotor_np.
        world_step_drawn_np`, the same map to rounding, noise drawn from the same process. (B, 16), (B, 4)
        float64 -> (B, 16)."""
        from kcbf.systems.quadrotor_np import world_step_drawn_np  # that module imports this one

        return world_step_drawn_np(self, x, u, dt)

    symmetry_kinds = ("auto", "translation_xy", "position_xy", "translation", "altitude", "none")

    def handcrafted_dictionary(self, **kwargs):
        """The paper's 47 functions, or 51 with the ground-effect terms (`variant`,
        `kcbf.dictionaries.quadrotor.quadrotor_dictionary`)."""
        from kcbf.dictionaries.quadrotor import quadrotor_dictionary

        return quadrotor_dictionary(**kwargs)

    def symmetry(self, kind: str = "auto") -> Symmetry:
        """Symmetries of the backup flow usable by the error bound (kcbf/systems/symmetry.py classes).

        - 'translation_xy': TranslationSymmetry over (x, y); the bounded output is (x, y) and distances are
          measured in the other 14 coordinates. Correct with and without ground effect.
        - 'translation': translations in (x, y, z), output p = (x, y, z), distances in the other 13. Correct
          only WITHOUT ground effect (gamma depends on z); refused when `ground_effect` is on.
        - 'position_xy' (what 'auto' gives): output p = (x, y, z), x and y carried by translation (z is
          invariant under it), distances in the other 14 coordinates. Correct with and without ground effect
          (the landing bound).
        - 'altitude': no symmetry used, output z only, distances in all 16 coordinates (sound; the x, y
          distances are wasted because z's flow does not depend on x, y, but the existing classes cannot
          express "output invariant under translations it does not contain").
        - 'none': output p = (x, y, z), distances in all 16 coordinates.

        The yaw symmetry is not offered: it rotates the velocity, which raw-coordinate distances can't follow.

        Args:
            kind: "auto" or one of the kinds above.

        Returns:
            The symmetry object for the bound's output.

        Raises:
            ValueError: an unknown kind, or "translation" with ground effect.
        """
        from kcbf.systems.symmetry import PartialTranslationSymmetry, Symmetry, TranslationSymmetry

        if kind == "translation_xy":
            return TranslationSymmetry(16, (0, 1), {})
        if kind == "translation":
            if self.ground_effect:
                raise ValueError("bound.symmetry: 'translation' (x, y, z) is not a symmetry of the quadrotor "
                                 "with ground effect (gamma depends on z); use translation_xy/altitude/none")
            return TranslationSymmetry(16, (0, 1, 2), {})
        if kind in ("auto", "position_xy"):
            return PartialTranslationSymmetry(16, (0, 1, 2), (0, 1), {})
        if kind == "altitude":
            return Symmetry(16, (2,), {})
        if kind == "none":
            return Symmetry(16, (0, 1, 2), {})
        raise ValueError(f"bound.symmetry: unknown symmetry {kind!r} for quadrotor; "
                         f"known: {', '.join(self.symmetry_kinds)}")

    def config(self) -> dict:
        keys = ("mass", "gravity", "inertia", "prop_diagonal", "k_f", "k_t", "K_v", "motor_resistance",
                "J_rot", "J_prop", "voltage_min", "voltage_max", "ground_effect", "rotor_radius",
                "ground_effect_side", "ground_effect_min_z", "thrust_noise", "noise_hold", "noise_seed",
                "max_speed", "integration_step")
        out = {k: getattr(self, k) for k in keys}
        out["inertia"] = list(self.inertia)
        return out


def _rk4(rates, x: torch.Tensor, h: float, k1: torch.Tensor) -> torch.Tensor:
    """One classical RK4 step of length h from x, with k1 = rates(x) given."""
    k2 = rates(torch.add(x, k1, alpha=0.5 * h))
    k3 = rates(torch.add(x, k2, alpha=0.5 * h))
    k4 = rates(torch.add(x, k3, alpha=h))
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
