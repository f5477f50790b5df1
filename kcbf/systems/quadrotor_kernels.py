"""The quadrotor's world step, compiled (`kcbf._jit`): `kcbf.systems.quadrotor_np.world_step_np` per state.

The numpy step is vectorised over the batch but makes ~45 numpy calls per field evaluation and 11 field
evaluations per Richardson substep, each call writing a (B,) or (B, 16) temporary. Measured on the 2-core VM
(docs/benchmarks.md), 10 substeps: one state 15-20 ms in numpy against 0.07-0.11 ms compiled, 256 states
30 against 8.6 ms, 2,048 states 112 against 68 ms (there the kernel is bound by its scalar sines, cosines and
square roots, which numpy computes with SIMD). The kernel runs the same
arithmetic per state in small buffers: the field of `Quadrotor._rates` with the ground effect's
extra force of `Quadrotor._extra_thrust` and an optional held noise force, RK4 steps of h and two of h / 2
per substep, y = y2 + (y2 - y1) / 15. The same formulas as the numpy step, in its order, except that the
ground effect's A ** 1.5 is A sqrt(A) and the sums of four terms (sum Omega^2, Omega^2 @ TM) run left to
right, which BLAS need not do: the two agree to rounding, not to the bit (tests/test_quadrotor_np.py: 1e-14
relative per step, both against `Quadrotor.step`).
"""

from __future__ import annotations

import math

import numpy as np

from kcbf._jit import njit


@njit
def _gamma(z, zmin, r, r2, dd2, D2):  # pragma: no cover - compiled
    """gamma(max(z, zmin)) as `quadrotor_np._gamma` gives it (A ** 1.5 as A sqrt(A), squares as products)."""
    z = max(z, zmin)
    z2 = 4 * z * z
    A1, A2, A3 = dd2 + z2, 2 * dd2 + z2, D2 + z2
    q = r / (4 * z)
    # A ** 1.5 as A * sqrt(A): within an ulp of pow, at a fifth of its cost here
    den = (1 - q * q - r2 * z / (A1 * math.sqrt(A1))
           - 0.5 * r2 * z / (A2 * math.sqrt(A2)) - 2 * r2 * z / (A3 * math.sqrt(A3)))
    return 1.0 / den


@njit
def _rates(y, u, noise, has_noise, ge, P, TM, gyro, dst):  # pragma: no cover - compiled
    """dst (16,) = the world field at y (16,) with the held input u (4,) (`quadrotor_np._rates` of
    `_extra`'s force). P (12,): k_f / m, k_f, m, g, the motor's linear and quadratic terms, the input gain,
    then the ground effect's z_min, r, r^2, side^2 and diagonal^2 (`quadrotor_np._Consts.kernel`)."""
    kf_m, k_f, mass, gravity, motor_lin, motor_quad, input_gain = P[0], P[1], P[2], P[3], P[4], P[5], P[6]
    cph, cth, cps = math.cos(y[3]), math.cos(y[4]), math.cos(y[5])
    sph, sth, sps = math.sin(y[3]), math.sin(y[4]), math.sin(y[5])
    w1, w2, w3 = y[9], y[10], y[11]
    W0, W1, W2, W3 = y[12] * y[12], y[13] * y[13], y[14] * y[14], y[15] * y[15]
    a = sph * w2 + cph * w3
    sec = 1.0 / cth
    dst[0], dst[1], dst[2] = y[6], y[7], y[8]
    dst[3] = w1 + sth * sec * a
    dst[4] = cph * w2 - sph * w3
    dst[5] = a * sec
    S = W0 + W1 + W2 + W3
    thrust = S * kf_m
    if ge or has_noise:
        extra = 0.0
        if ge:
            extra = k_f * S * (_gamma(y[2], P[7], P[8], P[9], P[10], P[11]) - 1)
            if has_noise:
                extra = extra + noise
        else:
            extra = noise
        thrust = thrust + extra / mass
    sc = sth * cph
    dst[6] = thrust * (cps * sc + sps * sph)
    dst[7] = thrust * (sps * sc - cps * sph)
    dst[8] = thrust * (cth * cph) - gravity
    g0, g1, g2 = w2 * w3, w1 * w3, w1 * w2
    dst[9] = W0 * TM[0, 0] + W1 * TM[1, 0] + W2 * TM[2, 0] + W3 * TM[3, 0] - gyro[0] * g0
    dst[10] = W0 * TM[0, 1] + W1 * TM[1, 1] + W2 * TM[2, 1] + W3 * TM[3, 1] - gyro[1] * g1
    dst[11] = W0 * TM[0, 2] + W1 * TM[1, 2] + W2 * TM[2, 2] + W3 * TM[3, 2] - gyro[2] * g2
    dst[12] = -motor_lin * y[12] - motor_quad * W0 + input_gain * u[0]
    dst[13] = -motor_lin * y[13] - motor_quad * W1 + input_gain * u[1]
    dst[14] = -motor_lin * y[14] - motor_quad * W2 + input_gain * u[2]
    dst[15] = -motor_lin * y[15] - motor_quad * W3 + input_gain * u[3]


@njit
def _rk4(y, h, k1, u, noise, has_noise, ge, P, TM, gyro, k2, k3, k4, tmp, dst):  # pragma: no cover
    """dst = one classical RK4 step of h from y with k1 = the field at y given (`quadrotor_np._rk4`)."""
    for i in range(16):
        tmp[i] = y[i] + (0.5 * h) * k1[i]
    _rates(tmp, u, noise, has_noise, ge, P, TM, gyro, k2)
    for i in range(16):
        tmp[i] = y[i] + (0.5 * h) * k2[i]
    _rates(tmp, u, noise, has_noise, ge, P, TM, gyro, k3)
    for i in range(16):
        tmp[i] = y[i] + h * k3[i]
    _rates(tmp, u, noise, has_noise, ge, P, TM, gyro, k4)
    for i in range(16):
        dst[i] = y[i] + (h / 6.0) * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])


@njit
def world_step(x, u, noise, has_noise, ge, h, n_sub, P, TM, gyro, out):  # pragma: no cover - compiled
    """out (B, 16) = `quadrotor_np.world_step_np` of x (B, 16) with u (B, 4) held and the noise force
    noise (B,) (read when has_noise): n_sub Richardson substeps of RK4 with step h."""
    y, k1, kh = np.empty(16), np.empty(16), np.empty(16)
    coarse, half, fine = np.empty(16), np.empty(16), np.empty(16)
    k2, k3, k4, tmp = np.empty(16), np.empty(16), np.empty(16), np.empty(16)
    for b in range(x.shape[0]):
        ub, nb = u[b], noise[b] if has_noise else 0.0
        for i in range(16):
            y[i] = x[b, i]
        for _ in range(n_sub):
            _rates(y, ub, nb, has_noise, ge, P, TM, gyro, k1)
            _rk4(y, h, k1, ub, nb, has_noise, ge, P, TM, gyro, k2, k3, k4, tmp, coarse)
            _rk4(y, 0.5 * h, k1, ub, nb, has_noise, ge, P, TM, gyro, k2, k3, k4, tmp, half)
            _rates(half, ub, nb, has_noise, ge, P, TM, gyro, kh)
            _rk4(half, 0.5 * h, kh, ub, nb, has_noise, ge, P, TM, gyro, k2, k3, k4, tmp, fine)
            for i in range(16):
                y[i] = fine[i] + (fine[i] - coarse[i]) / 15.0
        for i in range(16):
            out[b, i] = y[i]
