"""An exact dual active-set solver for the filter's small QPs: the nearest point of a polyhedron.

Every CBF-QP of kcbf, with the slack at zero, is a Euclidean projection

    min_v ||v||^2   s.t.   A v >= c          (A (r, m), r rows, m <= a handful of inputs)

(v = u - u0 for the plain cost, the constraint rows G and the input box stacked into A). This module solves it
with the dual method of Goldfarb and Idnani (Math. Programming 27, 1983) specialised to an identity Hessian:
start at the unconstrained minimum v = 0, take the most violated row, and move along the part of its normal
that keeps the active rows active, dropping an active row whenever its multiplier would turn negative. Every
iterate is the exact minimiser over the rows kept active, the active rows stay linearly independent (at most
m of them), and the method ends in finitely many steps either at the optimum (all rows met, multipliers
>= 0: the KKT conditions, so the answer is the exact minimiser up to rounding) or with a proof that the rows
cannot all be met (a violated row whose normal lies in the span of active rows with no multiplier to give
way: a Farkas certificate).

For the filter the common case is a nominal input that already meets every row: one matrix-vector product.
With a few rows active it takes a few iterations of m x m algebra, far cheaper than an interior-point solve
through Clarabel (docs/benchmarks.md). `kcbf.safety.qp.CBFQP(backend="active_set")` uses this
solver and hands infeasible problems (which need the slack) and any numerical trouble to Clarabel.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["nearest_point"]


def _basis(rows: list[list[float]]):
    """Gram-Schmidt (twice, for orthogonality to rounding) of linearly independent rows N_0..N_{k-1}:
    orthonormal E_0..E_{k-1} and upper-triangular R with N_j = sum_i R[i][j] E_i."""
    E: list[list[float]] = []
    R = [[0.0] * len(rows) for _ in rows]
    for j, a in enumerate(rows):
        z, q = _project_off(E, a)
        nz = math.sqrt(sum(t * t for t in z))
        for i, qi in enumerate(q):
            R[i][j] = qi
        R[j][j] = nz
        E.append([t / nz for t in z])
    return E, R


def _project_off(E: list[list[float]], a: list[float]):
    """a minus its projection on span(E) (orthonormal rows), projected twice; and the coefficients E_i . a."""
    q = [0.0] * len(E)
    z = list(a)
    for _ in range(2):
        for i, e in enumerate(E):
            d = sum(ei * zi for ei, zi in zip(e, z, strict=False))
            q[i] += d
            z = [zi - d * ei for zi, ei in zip(z, e, strict=False)]
    return z, q


def _back_substitute(R: list[list[float]], q: list[float]) -> list[float]:
    """Solve R x = q for upper-triangular R (k x k)."""
    k = len(q)
    x = [0.0] * k
    for j in range(k - 1, -1, -1):
        x[j] = (q[j] - sum(R[j][t] * x[t] for t in range(j + 1, k))) / R[j][j]
    return x


def nearest_point(A: np.ndarray, c: np.ndarray, tol: float = 1e-11, max_iter: int | None = None):
    """Minimise ||v||^2 subject to A v >= c.

    The active rows are kept as an orthonormal basis E of their span and the triangular R with N^T = E^T R
    (at most m rows of length m, in plain Python floats: for m <= ~6 this beats numpy's per-call cost);
    the rows' residuals A v - c are one numpy product per added row.

    Args:
        A: (r, m) float64 rows (best scaled to comparable norms; the filters normalise them).
        c: (r,) right-hand sides.
        tol: a row counts as met when A_i v >= c_i - tol * max(1, |c_i|).
        max_iter: limit on added + dropped rows (default 4 (r + m)).

    Returns:
        (v (m,), active (list of row indices), lam (list of their multipliers, >= 0), status) with status
        "solved", "infeasible" (no v meets every row; v is then the last iterate) or "iteration_limit".
    """
    r, m = A.shape
    if c.max() <= tol:  # every row met at v = 0 (c_i <= tol <= tol max(1, |c_i|)): the common case
        return np.zeros(m), [], [], "solved"
    thr = tol * np.maximum(1.0, np.abs(c))
    s = -c  # A v - c at v = 0
    p = int(np.argmin(s + thr))
    if s[p] + thr[p] >= 0.0:
        return np.zeros(m), [], [], "solved"
    limit = 4 * (r + m) if max_iter is None else int(max_iter)
    v = [0.0] * m
    act: list[int] = []
    lam: list[float] = []
    E: list[list[float]] = []
    R: list[list[float]] = []
    it = 0
    while True:
        ap = A[p].tolist()
        cp = float(c[p])
        app = sum(t * t for t in ap)
        if not app > 0.0:  # 0 v >= c_p > 0: no v meets this row
            return np.array(v), act, lam, "infeasible"
        lam_p = 0.0
        while True:  # move until row p is met (then it joins the active set)
            it += 1
            if it > limit:
                return np.array(v), act, lam, "iteration_limit"
            z, q = _project_off(E, ap)  # primal direction: ap off the active rows' span
            rr = _back_substitute(R, q) if act else []  # dual direction: N^T rr = projection of ap
            t2, jdrop = math.inf, -1  # partial step: the largest t keeping every multiplier >= 0
            for j, rj in enumerate(rr):
                if rj > 0.0 and lam[j] / rj < t2:
                    t2, jdrop = lam[j] / rj, j
            zz = sum(t * t for t in z)
            if zz <= 1e-14 * app:  # ap in the span of the active rows: only the multipliers can move
                if jdrop < 0:
                    return np.array(v), act, lam, "infeasible"
                t1 = math.inf
                t = t2
            else:
                t1 = (
                    cp - sum(a * b for a, b in zip(ap, v, strict=False))
                ) / zz  # full step: row p met with equality
                t = min(t1, t2)
                v = [vi + t * zi for vi, zi in zip(v, z, strict=False)]
            lam = [lj - t * rj for lj, rj in zip(lam, rr, strict=False)]
            lam_p += t
            if t1 <= t2:
                act.append(p)
                lam.append(lam_p)
                nz = math.sqrt(zz)
                for i, row in enumerate(R):
                    row.append(q[i])
                R.append([0.0] * (len(act) - 1) + [nz])
                E.append([t / nz for t in z])
                break
            del act[jdrop], lam[jdrop]
            E, R = _basis([A[i].tolist() for i in act])
        vn = np.array(v)
        s = A @ vn - c
        p = int(np.argmin(s + thr))
        if s[p] + thr[p] >= 0.0:
            return vn, act, lam, "solved"
