"""A certified Lipschitz constant of an MLP by semidefinite programming (LipSDP-Neuron, Fazlyab et al.,
"Efficient and Accurate Estimation of Lipschitz Constants for Deep Neural Networks", NeurIPS 2019).

For N(u) = W_L sigma(W_{L-1} ... sigma(W_0 u + b_0) ...) + b_L with sigma slope-restricted in [0, 1] (tanh,
softplus: 0 <= sigma' <= 1), stack the hidden units v = (v_1, ..., v_{L-1}) (n_h in all) and write
A = [blkdiag(W_0, ..., W_{L-2}), 0] and B = [0, I] (n_h x (n_0 + n_h)), so that v = sigma(A (u, v) + b).
Slope restriction gives, for every diagonal T >= 0 and every two inputs, the quadratic constraint
(dv)^T T (A dz) - (dv)^T T (dv) >= 0 per pair of points (dz = (du, dv)). If

    M(rho, T) = A^T T B + B^T T A - 2 B^T T B + blkdiag(-rho I_{n_0}, 0, ..., 0, W_L^T W_L) <= 0,

then ||N(u) - N(u')|| <= sqrt(rho) ||u - u'||. The SDP min rho over (rho, T) is solved by cvxpy; the
solution is then *verified* in float64 independently of the solver: with T = diag(max(t, 0)) fixed,
write M(0, T) = [[M11, M12], [M21, M22]] (input block first); if M22 is negative definite (checked by its
largest eigenvalue), the smallest rho with M(rho, T) <= 0 is the largest eigenvalue of the Schur complement
M11 - M12 M22^-1 M21, which is what is returned (inflated by 1e-9 relative and by an absolute margin
covering the eigenvalue computation's rounding). A solver failure or a T that does not verify returns None,
and the caller keeps its other certificate.
"""

from __future__ import annotations

import logging
import math

import numpy as np

log = logging.getLogger(__name__)

ROUNDING = 1.0 + 1e-9


def _stacked(weights: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A = [blkdiag(W_0, ..., W_{L-2}), 0] and B = [0, I] of the module docstring, (n_h, n_0 + n_h) each."""
    n0 = weights[0].shape[1]
    nh = sum(W.shape[0] for W in weights[:-1])
    A = np.zeros((nh, n0 + nh))
    r, c = 0, 0
    for W in weights[:-1]:
        A[r : r + W.shape[0], c : c + W.shape[1]] = W
        r, c = r + W.shape[0], c + W.shape[1]
    return A, np.hstack([np.zeros((nh, n0)), np.eye(nh)])


def _matrix(weights: list[np.ndarray], t: np.ndarray) -> np.ndarray:
    """M(0, diag(t)) of the module docstring, (n_0 + n_h) square."""
    A, B = _stacked(weights)
    TB = t[:, None] * B
    M = A.T @ TB + TB.T @ A - 2 * B.T @ TB
    WL = weights[-1]
    M[-WL.shape[1] :, -WL.shape[1] :] += WL.T @ WL
    return M


def verify(weights: list[np.ndarray], t: np.ndarray) -> float | None:
    """The smallest rho with M(rho, diag(t)) <= 0 (module docstring), inflated; None if M22 is not negative
    definite.

    Args:
        weights: [W_0 (m_1, n_0), ..., W_L (m_out, m_{L})] float64.
        t: (n_h,) multipliers (negative entries are set to 0).

    Returns:
        rho (so sqrt(rho) is a certified Lipschitz constant of the MLP), or None.
    """
    t = np.maximum(np.asarray(t, dtype=np.float64), 0.0)
    M = _matrix(weights, t)
    M = (M + M.T) / 2
    n0 = weights[0].shape[1]
    M11, M12, M22 = M[:n0, :n0], M[:n0, n0:], M[n0:, n0:]
    scale = max(1.0, float(np.abs(M).max()))
    top22 = float(np.linalg.eigvalsh(M22).max())
    if not top22 < -1e-8 * scale:
        return None
    S = M11 - M12 @ np.linalg.solve(M22, M12.T)
    S = (S + S.T) / 2
    # eigvalsh and the solve are backward stable: errors ~ n eps ||.|| (cond(M22) for the solve), covered by
    # an absolute margin relative to the entries and the conditioning of M22
    cond = float(np.abs(np.linalg.eigvalsh(M22)).max() / -top22)
    margin = 1e-12 * M.shape[0] * scale * cond
    rho = float(np.linalg.eigvalsh(S).max()) + margin
    return max(rho, 0.0) * ROUNDING


def lipsdp_bound(weights: list[np.ndarray], solver: str | None = None) -> float | None:
    """A certified Lipschitz constant (Euclidean) of the MLP with the given layer weights, or None.

    Args:
        weights: [W_0, ..., W_L] float64 (the first with any fixed input scaling folded in).
        solver: a cvxpy SDP solver name (default: cvxpy's choice, e.g. Clarabel or SCS).

    Returns:
        sqrt(rho) verified by `verify`, or None when the SDP fails or its multipliers do not verify.
    """
    import cvxpy as cp

    weights = [np.asarray(W, dtype=np.float64) for W in weights]
    n0 = weights[0].shape[1]
    nh = sum(W.shape[0] for W in weights[:-1])
    if nh == 0:
        return None
    t = cp.Variable(nh, nonneg=True)
    rho = cp.Variable(nonneg=True)
    A, B = _stacked(weights)
    T = cp.diag(t)
    WL = weights[-1]
    E = np.zeros((n0 + nh, n0 + nh))
    E[-WL.shape[1] :, -WL.shape[1] :] = WL.T @ WL
    P = np.zeros((n0 + nh, n0 + nh))
    P[:n0, :n0] = np.eye(n0)
    M = A.T @ T @ B + B.T @ T @ A - 2 * B.T @ T @ B + E - rho * P
    # a small margin keeps the multipliers strictly feasible, so that the float64 check passes
    margin = 1e-7 * max(1.0, float(np.abs(E).max()))
    prob = cp.Problem(cp.Minimize(rho), [(M + M.T) / 2 << -margin * np.eye(n0 + nh)])
    try:
        prob.solve(solver=solver)
    except (cp.error.SolverError, ValueError) as err:  # pragma: no cover - depends on the solver
        log.warning("lipsdp: the SDP failed (%s); keeping the other certificate", err)
        return None
    if t.value is None:
        log.warning("lipsdp: the SDP returned no solution (%s); keeping the other certificate", prob.status)
        return None
    rho_v = verify(weights, t.value)
    if rho_v is None:
        log.warning("lipsdp: the SDP's multipliers do not verify in float64; keeping the other certificate")
        return None
    return math.sqrt(rho_v)
