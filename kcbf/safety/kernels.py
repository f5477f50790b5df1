"""Compiled row assembly of the single-robot filter (`kcbf._jit`): `RobustCBFFilter.assemble` in one call.

The formulas and the order of operations of the numpy path (`RobustCBFFilter.assemble`,
`distance_barrier_rows`): for obstacle j and step k, with d = p_hat_k - c_j, R = r_j + rho_k (rho_0 = 0,
rho_k = e_k + sample margin), h = d . d - R^2 and B = Q_k[pos] g(x),

    a = 2 d^T B,   b = a . pi(x) - alpha h,

then the terminal row a = grad h^S Q_K g(x), b = a . pi(x) - alpha h^S, then every row divided by
max(||a||, floor).
"""

from __future__ import annotations

import math

from kcbf._jit import njit


@njit
def planar_rows(x, xs, Qg, e, u_b, p0, p1, centers, radii, margin, alpha, terminal, hS, gS, floor, G, b,
                out):  # pragma: no cover - compiled (tests call it compiled)
    """Rows G u >= b of the robust CBF-QP at one state, written into G (rows, m) and b (rows,).

    Args:
        x: (n,) the measured state. xs: (K+1, n) its prediction. Qg: (K+1, n, m) Q_k g(x). e: (K+1,) the
        error bound. u_b: (m,) pi(x). p0, p1: the position coordinates. centers: (M, 2), radii: (M,) the
        obstacles. margin: the inter-sample margin. alpha: the class-K gain. terminal: add the terminal
        row, from hS (float) and gS (n,) = grad h^S at xs[K]. floor: the row-norm floor.
        G, b: the outputs, obstacle-major (obstacle j, step k at row j (K+1) + k), then the terminal row.
        out: (3,) output: the smallest true barrier at x, the smallest robust barrier at k = 0 and over
        the horizon (+inf without obstacles).
    """
    K1 = xs.shape[0]
    m = Qg.shape[2]
    h_now = h_k0 = min_h = math.inf
    row = 0
    for j in range(centers.shape[0]):
        cx, cy, r = centers[j, 0], centers[j, 1], radii[j]
        hx = (x[p0] - cx) * (x[p0] - cx) + (x[p1] - cy) * (x[p1] - cy) - r * r
        h_now = min(h_now, hx)
        for k in range(K1):
            R = r + (0.0 if k == 0 else e[k] + margin)
            d0, d1 = xs[k, p0] - cx, xs[k, p1] - cy
            h = d0 * d0 + d1 * d1
            h -= R * R
            bb = 0.0
            for q in range(m):
                a = d0 * Qg[k, p0, q]
                a += d1 * Qg[k, p1, q]
                a *= 2.0
                G[row, q] = a
                bb += a * u_b[q]
            b[row] = bb - alpha * h
            min_h = min(min_h, h)
            if k == 0:
                h_k0 = min(h_k0, h)
            row += 1
    if terminal:
        bb = 0.0
        for q in range(m):
            a = 0.0
            for i in range(gS.shape[0]):
                a += gS[i] * Qg[K1 - 1, i, q]
            G[row, q] = a
            bb += a * u_b[q]
        b[row] = bb - alpha * hS
        row += 1
    for i in range(row):
        if m == 2:
            s = math.hypot(G[i, 0], G[i, 1])
        else:
            s = 0.0
            for q in range(m):
                s += G[i, q] * G[i, q]
            s = math.sqrt(s)
        s = max(s, floor)
        for q in range(m):
            G[i, q] /= s
        b[i] /= s
    out[0], out[1], out[2] = h_now, h_k0, min_h


@njit
def nominal_rows(G, b, u0, met_tol, active_tol, lo, hi, scale, active):  # pragma: no cover - compiled
    """The exact QP paths' first test (`CBFQP.solve`): G (r, m), b (r,), u0 (m,) -> 0 when an entry is not
    finite, 1 when u0 lies in the box lo <= u0 <= hi (m,) (the bounds already widened by the tolerance) and
    meets every row G_i u0 - b_i >= -met_tol (then u0 is the solution; active (r,) gets G_i u0 - b_i <=
    active_tol scale_i), 2 when a solver must answer and u0 lies in the box, 3 when it lies outside.
    scale (r,) gets max(1, |b_i|)."""
    r, m = G.shape
    inside = True
    for q in range(m):
        if not math.isfinite(u0[q]):
            return 0
        if not lo[q] <= u0[q] <= hi[q]:
            inside = False
    lowest = math.inf
    for i in range(r):
        if not math.isfinite(b[i]):
            return 0
        s = 0.0
        for q in range(m):
            if not math.isfinite(G[i, q]):
                return 0
            s += G[i, q] * u0[q]
        s -= b[i]
        scale[i] = max(1.0, abs(b[i]))
        active[i] = s <= active_tol * scale[i]
        lowest = min(lowest, s)
    if not inside:
        return 3
    return 1 if lowest >= -met_tol else 2


@njit
def solution_rows(G, b, u, slack, check_tol, active_tol, scale, active):  # pragma: no cover - compiled
    """What the exact QP paths check of a solver's answer u (m,) with slack: 0 when u is not finite, 2 when a
    row misses G_i u - b_i >= -check_tol scale_i (scale (r,) = max(1, |b_i|)), else 1; active (r,) gets
    G_i u + slack - b_i <= active_tol scale_i (written for every row when the answer is 1)."""
    r, m = G.shape
    for q in range(m):
        if not math.isfinite(u[q]):
            return 0
    for i in range(r):
        s = 0.0
        for q in range(m):
            s += G[i, q] * u[q]
        s -= b[i]
        if not s >= -check_tol * scale[i]:
            return 2
        active[i] = s + slack <= active_tol * scale[i]
    return 1


@njit
def rows_met(G, b, u, tol):  # pragma: no cover - compiled
    """`kcbf.safety.certify.rows_met`: every row G_i u - b_i >= -tol (|G_i| . |u| + |b_i|) (NaN fails)."""
    r, m = G.shape
    for i in range(r):
        lhs = 0.0
        mag = 0.0
        for q in range(m):
            lhs += G[i, q] * u[q]
            mag += abs(G[i, q]) * abs(u[q])
        lhs -= b[i]
        if not lhs >= -tol * (mag + abs(b[i])):
            return False
    return True
