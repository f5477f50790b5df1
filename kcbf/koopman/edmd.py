"""Closed-form regularised EDMD (eq. 13a) in float64.

Plain form:      A = argmin ||A Z - Z'||_F^2 + ridge ||A||_F^2
Increment form:  A = I + Delta,  Delta = argmin ||Delta Z - (Z' - Z)||_F^2 + ridge ||Delta||_F^2
(the authors' choice: the ridge then shrinks towards the identity, i.e. towards 'nothing moves').
Rows listed in `fixed_rows` are set exactly (e.g. the constant feature: A[0] = e_0, so 1 stays 1).
Columns are scaled to unit RMS before solving (dictionary features differ by orders of magnitude), and the
least-squares problem is solved by an SVD-based solver on the stacked system [Z; sqrt(ridge) I], never by
forming normal equations.
"""

from __future__ import annotations

import numpy as np
import torch


def fit_edmd(Z: np.ndarray, Zp: np.ndarray, ridge: float = 0.0, increment: bool = True,
             fixed_rows: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Fit A with z_{k+1} ~= A z_k.

    Args:
        Z: (N, D) lifted snapshots phi(x_k).
        Zp: (N, D) their successors phi(x_{k+1}).
        ridge: Tikhonov weight (>= 0) on A (or on A - I in increment form), in the scaled coordinates.
        increment: fit the increment Z' - Z.
        fixed_rows: {row: (D,) values} rows of A set exactly.

    Returns:
        (D, D) float64 A.

    Raises:
        ValueError: Z and Zp not equal (N, D) arrays, non-finite lifted data, a negative ridge.
    """
    Z = np.asarray(Z, dtype=np.float64)
    Zp = np.asarray(Zp, dtype=np.float64)
    if Z.ndim != 2 or Z.shape != Zp.shape:
        raise ValueError(f"edmd: Z and Z' must be equal (N, D) arrays, got {Z.shape} and {Zp.shape}")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"edmd.ridge: must be >= 0, got {ridge}")
    if not (np.all(np.isfinite(Z)) and np.all(np.isfinite(Zp))):
        raise ValueError("edmd: lifted data contain NaN or inf (check the dictionary on the data range)")
    N, D = Z.shape
    target = Zp - Z if increment else Zp
    scale = np.sqrt(np.mean(Z**2, axis=0))
    scale[scale < 1e-300] = 1.0
    Zs = Z / scale
    if ridge > 0:
        lhs = np.vstack([Zs, np.sqrt(ridge) * np.eye(D)])
        rhs = np.vstack([target, np.zeros((D, D))])
    else:
        lhs, rhs = Zs, target
    sol, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)  # (D, D): Zs @ sol ~ target
    A = (sol / scale[:, None]).T
    if increment:
        A = A + np.eye(D)
    for r, row in (fixed_rows or {}).items():
        A[r] = np.asarray(row, dtype=np.float64)
    return A


def fit_gated(dictionary, X: np.ndarray, Xp: np.ndarray, bands, ridge: float = 0.0, increment: bool = True,
              fix_constant: bool = True) -> np.ndarray:
    """A = blockdiag(A_1, ..., A_P) for a `kcbf.dictionaries.gated.GatedDictionary`: block p is `fit_edmd` of
    the base dictionary on the pairs whose start x[coord] lies in bands[p] = (lo, hi) (None: unbounded), so
    each block is the plain EDMD model of its band.

    Args:
        X, Xp: (N, n) state pairs x_k, x_{k+1}.
        bands: P pairs (lo, hi).
        fix_constant: keep each block's constant feature (the base's `constant_index`) at e_1.
    """
    P, base = dictionary.P, dictionary.base
    if len(bands) != P:
        raise ValueError(f"dictionary.fit_bands: need {P} bands (one per block), got {len(bands)}")
    X, Xp = np.asarray(X, dtype=np.float64), np.asarray(Xp, dtype=np.float64)
    c = dictionary.coord
    A = np.zeros((dictionary.D, dictionary.D))
    ci = getattr(base, "constant_index", None) if fix_constant else None
    for p, (lo, hi) in enumerate(bands):
        m = np.ones(X.shape[0], dtype=bool)
        if lo is not None:
            m &= X[:, c] >= float(lo)
        if hi is not None:
            m &= X[:, c] <= float(hi)
        if m.sum() < 2 * base.D:
            raise ValueError(f"dictionary.fit_bands[{p}] = [{lo}, {hi}]: only {int(m.sum())} samples of "
                             f"x[{c}] there, need >= {2 * base.D}")
        with torch.no_grad():
            Z = base(torch.from_numpy(X[m])).numpy()
            Zp = base(torch.from_numpy(Xp[m])).numpy()
        fixed = {ci: np.eye(base.D)[ci]} if ci is not None else None
        A[dictionary.block(p), dictionary.block(p)] = fit_edmd(Z, Zp, ridge=ridge, increment=increment,
                                                               fixed_rows=fixed)
    return A


def cap_spectrum(A: np.ndarray, cap: float, keep: float = 1e-9) -> tuple[np.ndarray, int]:
    """Shrink every eigenvalue of A with |lambda| > cap radially onto the circle |lambda| = cap.

    A stabilisation of last resort for a least-squares fit that came out unstable (the 51 quadrotor
    functions on near-ground data: their ground-effect features grow along descending trajectories and least
    squares gives them modes with |lambda| up to 1.5 per step). Eigenvalues within `keep` of 1 + 0j are left
    alone (the constant feature's exact 1). The modes' eigenvectors are kept, so the fit changes only along
    the capped modes; A stays real because complex pairs are scaled alike.

    Returns:
        (capped A (D, D), number of eigenvalues moved).
    """
    if not (np.isfinite(cap) and cap > 0):
        raise ValueError(f"edmd.spectral_cap: must be a positive number, got {cap}")
    lam, V = np.linalg.eig(A)
    mag = np.abs(lam)
    move = (mag > cap) & (np.abs(lam - 1.0) > keep)
    if not move.any():
        return A.copy(), 0
    lam2 = np.where(move, lam / mag * cap, lam)
    A2 = (V @ np.diag(lam2) @ np.linalg.inv(V)).real
    return A2, int(move.sum())


def lifted_residuals(A: np.ndarray, Z: np.ndarray, Zp: np.ndarray) -> np.ndarray:
    """One-step lifted residual norms ||A phi(x_k) - phi(x_{k+1})||.

    Args:
        A: (D, D) the fitted matrix.
        Z: (N, D) lifted snapshots phi(x_k).
        Zp: (N, D) their successors phi(x_{k+1}).

    Returns:
        (N,) residual norms.
    """
    return np.linalg.norm(Z @ A.T - Zp, axis=1)
