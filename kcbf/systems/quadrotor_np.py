"""Fast float64 numpy versions of the quadrotor's vector field, its forward-mode tangents and the world step.

`kcbf/systems/quadrotor.py` is the reference (torch, written for autograd and the simulator); this module
computes the same quantities with numpy for the sensitivity computations of `kcbf/backup/quadrotor_flow.py`,
where per-operation overhead dominates (a few states per call) or where torch's forward-mode autodiff is far
too slow (hundreds of states, thousands of steps).

- `rates_np`: `Quadrotor._rates` (nominal field, optional input and extra force along b3).
- `rates_and_tangent_np`: the world vector field (nominal + ground effect when configured + an optional held
  noise force) and its directional derivatives J_x dx + J_u du for tangent matrices dx (B, 16, c),
  du (B, 4, c).
- `world_step_drawn_np`: `Quadrotor.step` in numpy, the system's thrust noise drawn as it draws it.
- `world_step_np`: `Quadrotor.step` with the noise off (or a given held noise force): Richardson-extrapolated
  RK4 substeps no longer than `integration_step`.

How the tangents are formed: the state Jacobian has 60 non-zero entries (57 without ground effect), written
block by block into a (B, 16, 16) buffer whose constant entries are set once, and the tangents are one
batched matmul. Propagating the tangent columns row by row instead (one broadcast multiply-add per non-zero
entry) was slower for every batch size tried (docs/benchmarks.md has the timings).

For a handful of states the cost is the number of numpy calls, not the arithmetic: `_PolyKernel` evaluates
the field and its Jacobian (and, fused by kcbf/backup/quadrotor_flow.py, the hover backup's voltages and their
Jacobian) as polynomials in a few base quantities in about 15 numpy calls, ~4x fewer than the block code.

Layout: states (B, 16) in the order of `Quadrotor.state_names`, inputs (B, 4), tangents (B, 16, c) /
(B, 4, c); everything float64.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from kcbf import _jit
from kcbf.systems.quadrotor import Quadrotor

__all__ = ["rates_np", "rates_and_tangent_np", "world_step_np", "world_step_drawn_np",
           "ground_effect_gain_np"]


# ------------------------------------------------------------------------------------------------ constants
@dataclass(frozen=True)
class _Consts:
    """Numpy copies of a Quadrotor's constants (see `Quadrotor.__init__`)."""

    key: tuple
    mass: float
    gravity: float
    k_f: float
    kf_m: float          # k_f / m
    TM: np.ndarray       # (4, 3): J^-1 tau = W @ TM
    TMt2: np.ndarray     # (3, 4): 2 TM^T (d w_dot / d Omega = TMt2 * Omega)
    gyro: np.ndarray     # (3,)
    E_gyro: np.ndarray   # (3, 9): d(gyro term)/dw flattened = w @ E_gyro
    motor_lin: float
    motor_quad: float
    input_gain: float
    zmin: float
    r: float
    r2: float
    dd2: float
    D2: float
    integration_step: float
    kernel: np.ndarray   # (12,): the scalars `quadrotor_kernels._rates` reads, in its order


_CACHE: weakref.WeakKeyDictionary[Quadrotor, _Consts] = weakref.WeakKeyDictionary()


def _key(system: Quadrotor) -> tuple:
    return (system.mass, system.gravity, system.k_f, system.k_t, tuple(system.inertia), system.arm,
            system._motor_lin, system._motor_quad,
            system.input_gain, system.ground_effect_min_z, system.rotor_radius, system.ground_effect_side,
            system.prop_diagonal, system.integration_step)


def _consts(system) -> _Consts:
    """Constants of `system` (cached per instance, refreshed when its constants change).

    Raises:
        ValueError: `system` is not a `Quadrotor`.
    """
    if not isinstance(system, Quadrotor):
        raise ValueError(f"quadrotor_np: expected a kcbf.systems.Quadrotor, got {type(system).__name__}")
    key = _key(system)
    c = _CACHE.get(system)
    if c is not None and c.key == key:
        return c
    TM = system._torque_map.detach().cpu().numpy().astype(np.float64).copy()
    gyro = system._gyro.detach().cpu().numpy().astype(np.float64).copy()
    # gyro term -gyro_i * (w2 w3, w1 w3, w1 w2)_i; its derivative (i, j) is -gyro_i * w_k, k the third index
    E = np.zeros((3, 3, 3))  # E[k, i, j]
    for i, j, k in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        E[k, i, j] = -gyro[i]
    c = _Consts(key=key, mass=system.mass, gravity=system.gravity, k_f=system.k_f,
                kf_m=system.k_f / system.mass, TM=TM, TMt2=np.ascontiguousarray(2.0 * TM.T), gyro=gyro,
                E_gyro=E.reshape(3, 9), motor_lin=system._motor_lin, motor_quad=system._motor_quad,
                input_gain=system.input_gain, zmin=system.ground_effect_min_z, r=system.rotor_radius,
                r2=system.rotor_radius**2, dd2=system.ground_effect_side**2, D2=system.prop_diagonal**2,
                integration_step=system.integration_step,
                kernel=np.array([system.k_f / system.mass, system.k_f, system.mass, system.gravity,
                                 system._motor_lin, system._motor_quad, system.input_gain,
                                 system.ground_effect_min_z, system.rotor_radius, system.rotor_radius**2,
                                 system.ground_effect_side**2, system.prop_diagonal**2]))
    _CACHE[system] = c
    return c


# ------------------------------------------------------------------------------------------------ checks
def _as_batch(a, shape_tail: tuple[int, ...], name: str, B: int | None = None) -> np.ndarray:
    """A finite float64 numpy array of shape (B, *shape_tail); ValueError naming `name` otherwise."""
    if not isinstance(a, np.ndarray):
        tail = "".join(f", {d}" for d in shape_tail)
        raise ValueError(f"{name}: expected a float64 numpy array of shape (B{tail}), got {type(a).__name__}")
    if a.dtype != np.float64:
        raise ValueError(f"{name}: expected dtype float64, got {a.dtype}")
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail or a.shape[0] == 0:
        want = ", ".join(["B" if B is None else str(B), *map(str, shape_tail)])
        raise ValueError(f"{name}: expected shape ({want}) with B >= 1, got {tuple(a.shape)}")
    if B is not None and a.shape[0] != B:
        raise ValueError(f"{name}: batch size {a.shape[0]} does not match the states' {B}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _as_tangent(a, rows: int, name: str, B: int, cols: int | None = None) -> np.ndarray:
    if not isinstance(a, np.ndarray) or a.dtype != np.float64 or a.ndim != 3 or a.shape[:2] != (B, rows) \
            or (cols is not None and a.shape[2] != cols):
        got = f"{type(a).__name__} {getattr(a, 'dtype', '')} {tuple(getattr(a, 'shape', ()))}"
        want = f"({B}, {rows}, {'c' if cols is None else cols})"
        raise ValueError(f"{name}: expected a float64 numpy array of shape {want}, got {got}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


# ------------------------------------------------------------------------------------------------ field
def _checked_state_input(system, x, u):
    """Constants of `system` and the validated states (B, 16) and inputs (B, 4) or None."""
    c = _consts(system)
    x = _as_batch(x, (16,), "x")
    B = x.shape[0]
    if u is not None:
        u = _as_batch(u, (4,), "u", B)
    return c, x, u, B


def _gamma(c: _Consts, z: np.ndarray) -> np.ndarray:
    """gamma(max(z, zmin)) with the operation order of `Quadrotor.ground_effect_gain`. (B,) -> (B,)."""
    z = np.maximum(z, c.zmin)
    z2 = 4 * z * z
    den = (1 - (c.r / (4 * z)) ** 2 - c.r2 * z / (c.dd2 + z2) ** 1.5
           - 0.5 * c.r2 * z / (2 * c.dd2 + z2) ** 1.5 - 2 * c.r2 * z / (c.D2 + z2) ** 1.5)
    return 1.0 / den


def _gamma_and_slope(c: _Consts, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gamma(max(z, zmin)) and d/dz of it (0 where z < zmin; at z == zmin the one-sided slope from above,
    as torch.clamp's gradient). (B,) -> (B,), (B,)."""
    gam = _gamma(c, z)
    zc = np.maximum(z, c.zmin)
    z2 = 4 * zc * zc
    A1, A2, A3 = c.dd2 + z2, 2 * c.dd2 + z2, c.D2 + z2
    # d/dz [z A^-1.5] = A^-2.5 (A - 12 z^2),  d/dz -(r / 4z)^2 = r^2 / (8 z^3)
    dden = (c.r2 / (8 * zc**3) - c.r2 * ((A1 - 3 * z2) / A1**2.5 + 0.5 * (A2 - 3 * z2) / A2**2.5
                                         + 2 * (A3 - 3 * z2) / A3**2.5))
    slope = -dden * gam * gam
    slope = np.where(z >= c.zmin, slope, 0.0)
    return gam, slope


def ground_effect_gain_np(system: Quadrotor, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gamma(max(z, ground_effect_min_z)) of `Quadrotor.ground_effect_gain` and its derivative in z (zero
    below the floor). z: (B,) float64 -> ((B,), (B,))."""
    c = _consts(system)
    if not isinstance(z, np.ndarray) or z.dtype != np.float64 or z.ndim != 1 or not np.isfinite(z).all():
        raise ValueError("z: expected a finite float64 numpy array of shape (B,)")
    return _gamma_and_slope(c, z)


def _extra(c: _Consts, x: np.ndarray, ground_effect: bool, noise: np.ndarray | None) -> np.ndarray | None:
    """Unmodelled force along b3 (N), as `Quadrotor._extra_thrust`. (B, 16) -> (B,) or None."""
    out = None
    if ground_effect:
        Om = x[:, 12:16]
        out = c.k_f * (Om * Om).sum(1) * (_gamma(c, x[:, 2]) - 1)
    if noise is not None:
        out = noise if out is None else out + noise
    return out


def _rates(c: _Consts, x: np.ndarray, u: np.ndarray | None, extra: np.ndarray | None) -> np.ndarray:
    """`Quadrotor._rates` in numpy, same operation order. (B, 16), (B, 4) | None, (B,) | None -> (B, 16)."""
    ang = x[:, 3:6]
    cs, sn = np.cos(ang), np.sin(ang)
    cph, cth, cps = cs[:, 0], cs[:, 1], cs[:, 2]
    sph, sth, sps = sn[:, 0], sn[:, 1], sn[:, 2]
    w1, w2, w3 = x[:, 9], x[:, 10], x[:, 11]
    Om = x[:, 12:16]
    W = Om * Om
    a = sph * w2 + cph * w3
    sec = 1.0 / cth
    out = np.empty_like(x)
    out[:, 0:3] = x[:, 6:9]
    out[:, 3] = w1 + sth * sec * a
    out[:, 4] = cph * w2 - sph * w3
    out[:, 5] = a * sec
    thrust = W.sum(1) * c.kf_m
    if extra is not None:
        thrust = thrust + extra / c.mass
    sc = sth * cph
    out[:, 6] = thrust * (cps * sc + sps * sph)
    out[:, 7] = thrust * (sps * sc - cps * sph)
    out[:, 8] = thrust * (cth * cph) - c.gravity
    gy = np.empty((x.shape[0], 3))
    np.multiply(w2, w3, out=gy[:, 0])
    np.multiply(w1, w3, out=gy[:, 1])
    np.multiply(w1, w2, out=gy[:, 2])
    out[:, 9:12] = W @ c.TM - c.gyro * gy
    Om_dot = -c.motor_lin * Om - c.motor_quad * W
    if u is not None:
        Om_dot = Om_dot + c.input_gain * u
    out[:, 12:16] = Om_dot
    return out


def rates_np(system: Quadrotor, x: np.ndarray, u: np.ndarray | None = None,
             extra: np.ndarray | None = None) -> np.ndarray:
    """x_dot of the nominal model with input u and an extra force along b3, as `Quadrotor._rates`.

    Args:
        system: a `Quadrotor`.
        x: (B, 16) float64 states.
        u: (B, 4) float64 motor voltages, or None (zero input).
        extra: (B,) float64 extra force along the body z axis b3 (N), or None.

    Returns:
        (B, 16) float64 x_dot.

    Raises:
        ValueError: not a Quadrotor, wrong shapes or dtypes, non-finite entries.
    """
    c, x, u, B = _checked_state_input(system, x, u)
    if extra is not None:
        extra = _as_batch(extra, (), "extra", B)
    return _rates(c, x, u, extra)


# ------------------------------------------------------------------------------------------------ Jacobian
def new_jacobian_buffer(B: int) -> np.ndarray:
    """A (B, 16, 16) Jacobian buffer with the constant entries of the quadrotor field set (d p_dot / d v = I,
    d phi_dot / d omega_x = 1); `_field_and_jacobian` writes every other non-zero entry of rows 0..11, and
    rows 12..15 are left to the caller (zero here)."""
    A = np.zeros((B, 16, 16))
    A[:, 0, 6] = A[:, 1, 7] = A[:, 2, 8] = 1.0
    A[:, 3, 9] = 1.0
    return A


_DIAG_OM = np.arange(12, 16)


def _field_and_jacobian(c: _Consts, x: np.ndarray, ground_effect: bool, noise: np.ndarray | None,
                        A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The input-free world field and its state Jacobian.

    Returns F = f(x) (+ ground effect when `ground_effect`, + noise force along b3 when given; no input term)
    (B, 16), and writes d F / d x into rows 0..11 of `A` (B, 16, 16) (a buffer from `new_jacobian_buffer`:
    constant entries preset, rows 12..15 untouched); returns also the diagonal d Omega_dot_i / d Omega_i
    (B, 4), which the caller puts into rows 12..15 (with its input term). The held noise force is constant
    (zero derivative)."""
    B = x.shape[0]
    ang = x[:, 3:6]
    cs, sn = np.cos(ang), np.sin(ang)
    cph, cth, cps = cs[:, 0], cs[:, 1], cs[:, 2]
    sph, sth, sps = sn[:, 0], sn[:, 1], sn[:, 2]
    w = x[:, 9:12]
    w1, w2, w3 = x[:, 9], x[:, 10], x[:, 11]
    Om = x[:, 12:16]
    W = Om * Om
    Wsum = W.sum(1)
    F = np.empty((B, 16))
    F[:, 0:3] = x[:, 6:9]

    # ---- attitude kinematics eta_dot = T(eta) w,  a = s_ph w2 + c_ph w3, b = c_ph w2 - s_ph w3
    sec = 1.0 / cth
    tth = sth * sec
    a = sph * w2 + cph * w3
    b = cph * w2 - sph * w3
    F[:, 3] = w1 + tth * a
    F[:, 4] = b
    F[:, 5] = a * sec
    # columns (phi, omega_y, omega_z) of rows 3..5: m_i * P_ij with m = (tan th, 1, sec th)
    m = np.empty((B, 3, 1))
    m[:, 0, 0] = tth
    m[:, 1, 0] = 1.0
    m[:, 2, 0] = sec
    P = np.empty((B, 3, 3))
    P[:, 0, 0] = P[:, 2, 0] = b
    np.negative(a, out=P[:, 1, 0])
    P[:, 0, 1] = P[:, 2, 1] = P[:, 1, 2] = sph
    P[:, 0, 2] = P[:, 2, 2] = P[:, 1, 1] = cph
    np.negative(P[:, 1, 2], out=P[:, 1, 2])
    P *= m
    A[:, 3:6, 3] = P[:, :, 0]
    A[:, 3:6, 10:12] = P[:, :, 1:3]
    sa = sec * a
    A[:, 3, 4] = sa * sec
    A[:, 5, 4] = sa * tth

    # ---- translational dynamics v_dot = T b3 - g e3, b3 = Rz(psi) q; the columns of Rz (q, dq/dphi,
    # dq/dtheta, Jq) give b3 and its derivatives in (phi, theta, psi) in one product.
    sc, ss, cc, cs_ = sth * cph, sth * sph, cth * cph, cth * sph
    Q = np.zeros((B, 3, 4))
    Q[:, 0, 0] = Q[:, 1, 3] = sc
    np.negative(sph, out=Q[:, 1, 0])
    Q[:, 2, 0] = Q[:, 0, 2] = cc
    np.negative(ss, out=Q[:, 0, 1])
    np.negative(cph, out=Q[:, 1, 1])
    np.negative(cs_, out=Q[:, 2, 1])
    np.negative(sc, out=Q[:, 2, 2])
    Q[:, 0, 3] = sph
    # Rz rows (cps, -sps, 0), (sps, cps, 0), (0, 0, 1)
    RQ = np.empty((B, 3, 4))
    RQ[:, 0] = cps[:, None] * Q[:, 0] - sps[:, None] * Q[:, 1]
    RQ[:, 1] = sps[:, None] * Q[:, 0] + cps[:, None] * Q[:, 1]
    RQ[:, 2] = Q[:, 2]
    b3 = RQ[:, :, 0]
    if ground_effect:
        gam, slope = _gamma_and_slope(c, x[:, 2])
        thrust_n = c.k_f * Wsum * gam  # N, total thrust with ground effect
        dT_dOm = (2.0 * c.kf_m) * gam
        A[:, 6:9, 2] = b3 * ((c.kf_m * Wsum) * slope)[:, None]
    else:
        thrust_n = c.k_f * Wsum
        dT_dOm = 2.0 * c.kf_m
    if noise is not None:
        thrust_n = thrust_n + noise
    T = thrust_n / c.mass
    F[:, 6:9] = b3 * T[:, None]
    F[:, 8] -= c.gravity
    np.multiply(RQ[:, :, 1:4], T[:, None, None], out=A[:, 6:9, 3:6])
    dOm_T = Om * (dT_dOm[:, None] if ground_effect else dT_dOm)  # (B, 4): d T / d Omega
    np.multiply(b3[:, :, None], dOm_T[:, None, :], out=A[:, 6:9, 12:16])

    # ---- rotational dynamics w_dot = W TM - gyro (w2 w3, w1 w3, w1 w2)
    gy = np.empty((B, 3))
    np.multiply(w2, w3, out=gy[:, 0])
    np.multiply(w1, w3, out=gy[:, 1])
    np.multiply(w1, w2, out=gy[:, 2])
    F[:, 9:12] = W @ c.TM - c.gyro * gy
    A[:, 9:12, 9:12] = (w @ c.E_gyro).reshape(B, 3, 3)
    np.multiply(c.TMt2, Om[:, None, :], out=A[:, 9:12, 12:16])

    # ---- motors (input-free part): Omega_dot = -lin Omega - quad W
    F[:, 12:16] = -c.motor_lin * Om - c.motor_quad * W
    diag = -c.motor_lin - (2.0 * c.motor_quad) * Om
    return F, diag


def rates_and_tangent_np(system: Quadrotor, x: np.ndarray, u: np.ndarray | None, dx: np.ndarray,
                         du: np.ndarray | None = None, ground_effect: bool | None = None,
                         noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The world vector field and its directional derivatives.

    xdot = f(x) + g u + d(x) + noise b3 / m, with d the ground-effect force k_f sum W (gamma(max(z, zmin))
    - 1) b3 / m when `ground_effect` is on; dxdot = J_x dx + J_u du (the ground-effect term differentiated in
    z (zero below zmin), Omega and the angles; the noise force is held, i.e. constant).

    Args:
        system: a `Quadrotor`.
        x: (B, 16) float64 states.
        u: (B, 4) float64 voltages, or None (zero input).
        dx: (B, 16, c) float64 state tangents.
        du: (B, 4, c) float64 input tangents, or None (zero).
        ground_effect: include the ground effect; None (default) follows `system.ground_effect`.
        noise: (B,) float64 held force along b3 (N), or None.

    Returns:
        xdot (B, 16) and dxdot (B, 16, c), float64.

    Raises:
        ValueError: not a Quadrotor, wrong shapes or dtypes, non-finite entries.
    """
    c, x, u, B = _checked_state_input(system, x, u)
    dx = _as_tangent(dx, 16, "dx", B)
    if du is not None:
        du = _as_tangent(du, 4, "du", B, dx.shape[2])
    if noise is not None:
        noise = _as_batch(noise, (), "noise", B)
    ge = system.ground_effect if ground_effect is None else bool(ground_effect)
    A = new_jacobian_buffer(B)
    F, diag = _field_and_jacobian(c, x, ge, noise, A)
    A[:, _DIAG_OM, _DIAG_OM] = diag
    if u is not None:
        F[:, 12:16] += c.input_gain * u
    dxdot = A @ dx
    if du is not None:
        dxdot[:, 12:16] += c.input_gain * du
    return F, dxdot


# ------------------------------------------------------------------------------------------------ step
def _rk4(rates, x: np.ndarray, h: float, k1: np.ndarray) -> np.ndarray:
    """One classical RK4 step of length h from x with k1 = rates(x) given (order of the torch `_rk4`)."""
    k2 = rates(x + (0.5 * h) * k1)
    k3 = rates(x + (0.5 * h) * k2)
    k4 = rates(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def world_step_np(system: Quadrotor, x: np.ndarray, u: np.ndarray, dt: float,
                  noise: np.ndarray | None = None) -> np.ndarray:
    """`Quadrotor.step` in numpy: u held for dt, ground effect as configured, Richardson-extrapolated RK4
    substeps of length h <= `system.integration_step` (y = y2 + (y2 - y1) / 15 per substep).

    The system's own noise process is NOT drawn: `noise` is an optional (B,) force along b3 (N) held over
    the whole step (what `Quadrotor.step` adds after its draw); None = noise off.

    Args:
        system: a `Quadrotor`.
        x: (B, 16) float64 states.
        u: (B, 4) float64 voltages.
        dt: step length (s), > 0.
        noise: (B,) float64 or None.

    Returns:
        (B, 16) float64 states after dt.

    Raises:
        ValueError: not a Quadrotor, bad dt, wrong shapes or dtypes, non-finite entries.
    """
    c = _consts(system)
    x = _as_batch(x, (16,), "x")
    B = x.shape[0]
    u = _as_batch(u, (4,), "u", B)
    if noise is not None:
        noise = _as_batch(noise, (), "noise", B)
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a positive finite number, got {dt!r}")
    ge = system.ground_effect
    n_sub = max(1, math.ceil(dt / c.integration_step - 1e-9))
    h = dt / n_sub
    if _jit.ENABLED:  # the same substeps state by state, compiled (`kcbf.systems.quadrotor_kernels`)
        out = _compiled_step(c, x, u, noise, ge, h, n_sub)
        if out is not None:
            return out
    if not ge and noise is None:
        def rates(y):
            return _rates(c, y, u, None)
    else:
        def rates(y):
            return _rates(c, y, u, _extra(c, y, ge, noise))
    for _ in range(n_sub):
        k1 = rates(x)
        coarse = _rk4(rates, x, h, k1)
        half = _rk4(rates, x, 0.5 * h, k1)
        fine = _rk4(rates, half, 0.5 * h, rates(half))
        x = fine + (fine - coarse) / 15.0
    return x


def _compiled_step(c: _Consts, x: np.ndarray, u: np.ndarray, noise: np.ndarray | None, ge: bool, h: float,
                   n_sub: int) -> np.ndarray | None:
    """`world_step_np`'s substeps by `quadrotor_kernels.world_step`, or None when it cannot compile (the
    kernels are then off for the process, `kcbf._jit.disable`, and the numpy substeps answer)."""
    from kcbf.systems import quadrotor_kernels as qk

    out = np.empty((x.shape[0], 16))
    has_noise = noise is not None
    try:
        qk.world_step(np.ascontiguousarray(x), np.ascontiguousarray(u),
                      noise if has_noise else _NO_NOISE, has_noise, bool(ge), float(h), int(n_sub),
                      c.kernel, c.TM, c.gyro, out)
    except Exception as exc:  # noqa: BLE001 - a numba compile error: fall back, never fail the step
        if _jit.numba is None or not isinstance(exc, _jit.numba.core.errors.NumbaError):
            raise
        _jit.disable(f"quadrotor world step kernel: {exc}")
        return None
    return out


_NO_NOISE = np.zeros(1)


# ------------------------------------------------------------------------------------------ polynomial kernel
# For a handful of states the cost of the field and its Jacobian is the number of numpy calls, not the
# arithmetic. Every entry of F and d F / d x (and of the hover backup's voltages and their Jacobian) is a
# polynomial in a few base quantities of the state (x, cos and sin of the angles, tan and sec of phi and
# theta, sum Omega^2, gamma, gamma'); `_PolyKernel` evaluates any set of such polynomials with one gather and
# one multiply per degree (every monomial of degree d is a monomial of degree d - 1 times a base quantity)
# and one weighted segment sum, about 15 numpy calls for ~100 polynomials. The Jacobian polynomials are
# derived symbolically (`_poly_diff`) from the field's, so they cannot drift apart.
_BASE = tuple(f"x{i}" for i in range(16)) + ("c3", "c4", "c5", "s3", "s4", "s5", "t3", "t4", "sec3", "sec4",
                                             "S", "G", "Gp")
_B = {name: i for i, name in enumerate(_BASE)}
_ONES4 = np.ones(4)


def _pv(name: str, coef: float = 1.0) -> dict:
    """The polynomial coef * (base quantity `name`); polynomials are dicts sorted-monomial-tuple -> coef."""
    return {(_B[name],): float(coef)}


def _pconst(coef: float) -> dict:
    return {(): float(coef)} if coef != 0 else {}


def _padd(*ps: dict, signs=None) -> dict:
    out: dict = {}
    for k, p in enumerate(ps):
        sg = 1.0 if signs is None else signs[k]
        for m, v in p.items():
            out[m] = out.get(m, 0.0) + sg * v
    return {m: v for m, v in out.items() if v != 0.0}


def _pscale(p: dict, a: float) -> dict:
    return {m: a * v for m, v in p.items()} if a != 0 else {}


def _pmul(*ps: dict) -> dict:
    out: dict = {(): 1.0}
    for p in ps:
        nxt: dict = {}
        for m1, v1 in out.items():
            for m2, v2 in p.items():
                m = tuple(sorted(m1 + m2))
                nxt[m] = nxt.get(m, 0.0) + v1 * v2
        out = {m: v for m, v in nxt.items() if v != 0.0}
    return out


def _base_diff(b: int, j: int) -> dict:
    """d (base quantity b) / d x_j as a polynomial."""
    name = _BASE[b]
    if b < 16:
        return _pconst(1.0) if b == j else {}
    kind, k = name[:-1], int(name[-1]) if name[-1].isdigit() else -1
    if kind == "c" and j == k:
        return _pv(f"s{k}", -1.0)
    if kind == "s" and j == k:
        return _pv(f"c{k}")
    if kind == "t" and j == k:  # d tan / d angle = sec^2
        return _pmul(_pv(f"sec{k}"), _pv(f"sec{k}"))
    if kind == "sec" and j == k:  # d sec / d angle = sec tan
        return _pmul(_pv(f"sec{k}"), _pv(f"t{k}"))
    if name == "S" and 12 <= j < 16:
        return _pv(f"x{j}", 2.0)
    if name == "G" and j == 2:
        return _pv("Gp")
    if name == "Gp":
        raise ValueError("internal: gamma' has no derivative rule (only first derivatives are formed)")
    return {}


def _poly_diff(p: dict, j: int) -> dict:
    """d p / d x_j (product rule over the monomials' base quantities)."""
    out: dict = {}
    for m, v in p.items():
        for i, b in enumerate(m):
            d = _base_diff(b, j)
            if not d:
                continue
            rest = {m[:i] + m[i + 1:]: v}
            out = _padd(out, _pmul(rest, d))
    return out


def _field_polys(c: _Consts, ground_effect: bool) -> list[dict]:
    """The 16 polynomials of the input-free field (nominal drift, times gamma(z) on the thrust when
    `ground_effect`)."""
    x = [_pv(f"x{i}") for i in range(16)]
    c3, c4, c5, s3, s4, s5 = (_pv(n) for n in ("c3", "c4", "c5", "s3", "s4", "s5"))
    a = _padd(_pmul(s3, x[10]), _pmul(c3, x[11]))
    b = _padd(_pmul(c3, x[10]), _pmul(s3, x[11]), signs=(1, -1))
    T = _pmul(_pv("S", c.kf_m), _pv("G")) if ground_effect else _pv("S", c.kf_m)
    b3 = (_padd(_pmul(c5, s4, c3), _pmul(s5, s3)), _padd(_pmul(s5, s4, c3), _pmul(c5, s3), signs=(1, -1)),
          _pmul(c4, c3))
    F = [x[6], x[7], x[8], _padd(x[9], _pmul(_pv("t4"), a)), b, _pmul(_pv("sec4"), a)]
    F += [_pmul(T, b3[0]), _pmul(T, b3[1]), _padd(_pmul(T, b3[2]), _pconst(-c.gravity))]
    gy = (_pmul(x[10], x[11]), _pmul(x[9], x[11]), _pmul(x[9], x[10]))
    for i in range(3):
        terms = [_pscale(_pmul(x[12 + j], x[12 + j]), float(c.TM[j, i])) for j in range(4)]
        F.append(_padd(*terms, _pscale(gy[i], -float(c.gyro[i]))))
    for j in range(4):
        F.append(_padd(_pscale(x[12 + j], -c.motor_lin), _pscale(_pmul(x[12 + j], x[12 + j]), -c.motor_quad)))
    return F


class _PolyKernel:
    """Evaluates a list of polynomials in the base quantities for a batch of states.

    `outputs`: polynomials (dicts); each must be non-zero. `eval(x)` -> (len(outputs), B) values, row o the
    o-th polynomial at each state (a dense weight matmul for B <= DENSE_MAX_B, a gather and segment sum
    above)."""

    DENSE_MAX_B = 16

    def __init__(self, c: _Consts, outputs: list[dict], ground_effect: bool):
        self.c = c
        self.ground_effect = ground_effect
        monos: set = set()
        for p in outputs:
            if not p:
                raise ValueError("internal: empty output polynomial")
            monos.update(p)
        # close under "drop the last factor" so each monomial is parent * base quantity
        todo = [m for m in monos if len(m) >= 2]
        while todo:
            m = todo.pop()
            parent = m[:-1]
            if len(parent) >= 2 and parent not in monos:
                monos.add(parent)
                todo.append(parent)
        nb = len(_BASE)
        row = {(): 0}
        for i in range(nb):
            row[(i,)] = 1 + i
        self.levels = []
        nrow = 1 + nb
        maxdeg = max((len(m) for m in monos), default=1)
        for d in range(2, maxdeg + 1):
            ms = sorted(m for m in monos if len(m) == d)
            if not ms:
                continue
            start = nrow
            for m in ms:
                row[m] = nrow
                nrow += 1
            # one gather per level: rows (parents, factors) -> products
            pf = np.array([row[m[:-1]] for m in ms] + [row[(m[-1],)] for m in ms], dtype=np.intp)
            self.levels.append((start, nrow, len(ms), pf))
        self.nrow = nrow
        rows, coefs, starts = [], [], []
        self.C = np.zeros((len(outputs), nrow))  # dense weights, for small batches (one matmul)
        for o, p in enumerate(outputs):
            starts.append(len(rows))
            for m, v in sorted(p.items()):
                rows.append(row[m])
                coefs.append(v)
                self.C[o, row[m]] += v
        self.term_rows = np.array(rows, dtype=np.intp)
        self.term_coef = np.array(coefs)[:, None]
        self.starts = np.array(starts, dtype=np.intp)

    @staticmethod
    def flat_index(rows: np.ndarray, B: int) -> np.ndarray:
        """Indices into a C-ordered (n, B) array raveled, of the elements of `rows` (one-dimensional fancy
        indexing is several times faster than row indexing for small B)."""
        return (np.asarray(rows, dtype=np.intp)[:, None] * B + np.arange(B)).ravel()

    def workspace(self, B: int) -> tuple:
        """Work buffers for `eval` on B states (one per caller: `eval` writes into them): the monomial
        array M (rows = monomials, base quantities first), its flat view, the per-level flat gather indices
        and output views, and the views of M that `eval` writes (made once: view creation is a noticeable
        part of a small-batch evaluation)."""
        M = np.zeros((self.nrow, B))  # zeros: `eval` leaves G, G' unset without the ground effect, and the
        M[0] = 1.0  # dense product multiplies every row (0 x NaN from stale memory would be NaN)
        Mf = M.ravel()
        levels = [(self.flat_index(pf, B), n * B, Mf[start * B:stop * B])
                  for start, stop, n, pf in self.levels]
        # rows: 1 + base index (x 1..16, cos 17..19, sin 20..22, tan 23..24, sec 25..26, S 27, G 28, G' 29)
        views = (M[1:17], M[4:7], M[17:20], M[20:23], M[17:19], M[25:27], M[20:22], M[23:25], M[13:17],
                 M[27], M[28], M[29])
        return B, M, Mf, levels, views

    def eval(self, x: np.ndarray, ws: tuple | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """x: (B, 16) -> (n_outputs, B) (written into `out` when given, small batches only); `ws` from
        `workspace(B)` (None: a fresh one)."""
        B = x.shape[0]
        if ws is None:
            ws = self.workspace(B)
        if ws[0] != B:
            raise ValueError(f"internal: workspace for {ws[0]} states used with {B}")
        _, M, Mf, levels, (mx, ang, cos, sin, cos12, sec, sin12, tan, Om, S, G, Gp) = ws
        mx[...] = x.T
        np.cos(ang, out=cos)
        np.sin(ang, out=sin)
        np.divide(1.0, cos12, out=sec)   # sec phi, sec theta
        np.multiply(sin12, sec, out=tan)  # tan phi, tan theta
        np.dot(_ONES4, Om * Om, out=S)    # sum Omega^2
        if self.ground_effect:
            G[...], Gp[...] = _gamma_and_slope(self.c, x[:, 2])
        for fi, n, dest in levels:
            P = Mf[fi]
            np.multiply(P[:n], P[n:], out=dest)
        if B <= self.DENSE_MAX_B:
            return np.dot(self.C, M, out=out) if out is not None else self.C @ M
        P = M[self.term_rows]
        P *= self.term_coef
        return np.add.reduceat(P, self.starts, axis=0)


def _jacobian_polys(polys: list[dict], row_offset: int = 0) -> tuple[list[dict], list[int]]:
    """Non-zero entries of d polys / d x: (polynomials, flat indices (row_offset + i) * 16 + j)."""
    out, idx = [], []
    for i, p in enumerate(polys):
        for j in range(16):
            d = _poly_diff(p, j)
            if d:
                out.append(d)
                idx.append((row_offset + i) * 16 + j)
    return out, idx


def world_step_drawn_np(system: Quadrotor, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """`Quadrotor.step` in numpy, noise included: with `system.thrust_noise > 0` the force along b3 is drawn
    from the system's own seeded process (held, redrawn every noise_hold, as `Quadrotor.step` does), then
    `world_step_np`. The simulators and data collectors call this, so `system.thrust_noise` is never
    silently ignored."""
    noise = None
    if getattr(system, "thrust_noise", 0.0) > 0:
        import torch

        with torch.no_grad():
            xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))
            noise = system.draw_noise(xt, dt).numpy()
    return world_step_np(system, x, u, dt, noise)
