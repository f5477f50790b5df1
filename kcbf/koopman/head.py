"""Differentiable EDMD head (torch, float64): the closed-form regularised least-squares A of a batch, and the
quantities a training loss needs from it.

    ridge_head(Z, Z', ridge)  solves the same problem as `kcbf.koopman.edmd.fit_edmd` (column scaling to unit
    RMS, optional increment form, rows fixed exactly), by one linear solve of the normal equations
        (Zs^T Zs + ridge I) S = Zs^T T,     A_free = (S / scale)^T (+ I in increment form),
    which is differentiable w.r.t. Z and Z' (and so w.r.t. the dictionary's parameters). Nothing here
    back-propagates through an eigendecomposition: the spectral radius used by the stability penalty is the
    power estimate  rho_m(A) = ||A^m||_F^(1/m)  (m = 2^p, by repeated squaring with renormalisation), which is
    an upper bound of rho(A) (||A^m||_F >= ||A^m||_2 >= rho(A)^m) and converges to it as m grows.

The constant feature's row is fixed at e_0, so A = [[1, 0], [b, A']] and spec(A) = {1} U spec(A'): its
eigenvalue 1 carries no dynamics. `dynamic_block` removes it; stability targets refer to A'.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def ridge_head(
    Z: torch.Tensor,
    Zp: torch.Tensor,
    ridge: float = 0.0,
    increment: bool = True,
    fixed_rows: dict[int, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Closed-form A with z_{k+1} ~= A z_k on the snapshots (N, D) Z, Z'. Returns (D, D), differentiable."""
    if Z.ndim != 2 or Z.shape != Zp.shape:
        raise ValueError(
            f"head: Z and Z' must be equal (N, D) tensors, got {tuple(Z.shape)} and {tuple(Zp.shape)}"
        )
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"head ridge: must be >= 0, got {ridge}")
    N, D = Z.shape
    fixed = fixed_rows or {}
    free = [r for r in range(D) if r not in fixed]
    scale = torch.sqrt(torch.mean(Z * Z, dim=0))
    scale = torch.where(scale > 1e-300, scale, torch.ones_like(scale))
    Zs = Z / scale
    eye = torch.eye(D, dtype=Z.dtype, device=Z.device)
    A = torch.zeros(D, D, dtype=Z.dtype, device=Z.device)
    if free:
        target = (Zp - Z if increment else Zp)[:, free]
        G = Zs.T @ Zs + ridge * eye
        S = torch.linalg.solve(G, Zs.T @ target)  # (D, F)
        A_free = (S / scale[:, None]).T
        if increment:
            A_free = A_free + eye[free]
        A = A.index_copy(0, torch.tensor(free, device=Z.device), A_free)
    for r, row in fixed.items():
        A = A.index_copy(
            0,
            torch.tensor([r], device=Z.device),
            torch.as_tensor(row, dtype=Z.dtype, device=Z.device).reshape(1, D),
        )
    return A


def dynamic_block(A: torch.Tensor, constant_index: int | None) -> torch.Tensor:
    """A without the constant feature's row and column (its spectrum is spec(A) minus the constant's 1)."""
    if constant_index is None:
        return A
    keep = [i for i in range(A.shape[0]) if i != constant_index]
    idx = torch.tensor(keep, device=A.device)
    return A.index_select(0, idx).index_select(1, idx)


def spectral_radius_estimate(A: torch.Tensor, log2_power: int = 6) -> torch.Tensor:
    """Differentiable upper estimate ||A^m||_F^(1/m), m = 2^log2_power (>= rho(A))."""
    c = torch.linalg.matrix_norm(A)
    if float(c.detach()) == 0.0:
        return c
    B, log_norm = A / c, torch.log(c)
    for _ in range(int(log2_power)):
        B = B @ B
        log_norm = 2 * log_norm
        c = torch.linalg.matrix_norm(B)
        B, log_norm = B / c, log_norm + torch.log(c)
    return torch.exp(log_norm / 2 ** int(log2_power))


def spectral_norm_estimate(
    A: torch.Tensor, iters: int = 30, v0: torch.Tensor | None = None, return_vector: bool = False
):
    """||A||_2 by power iteration on A^T A with detached vectors (from v0 when given: a warm start); the value
    carries the gradient u v^T. With return_vector, also the final (detached) vector."""
    with torch.no_grad():
        v = (
            torch.ones(A.shape[1], dtype=A.dtype, device=A.device) / math.sqrt(A.shape[1])
            if v0 is None
            else v0
        )
        for _ in range(iters):
            w = A.T @ (A @ v)
            nw = torch.linalg.vector_norm(w)
            if float(nw) == 0.0:
                break
            v = w / nw
    s = torch.linalg.vector_norm(A @ v)
    return (s, v) if return_vector else s


def stability_penalty(
    A: torch.Tensor, target: float, kind: str = "radius", constant_index: int | None = 0, log2_power: int = 6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Hinge max(0, s - target) with s the radius estimate or the spectral norm of A'. Returns (penalty, s).
    The hinge is linear, not squared, so its pull does not fade as s approaches the target."""
    Ad = dynamic_block(A, constant_index)
    if kind == "radius":
        s = spectral_radius_estimate(Ad, log2_power)
    elif kind == "norm":
        s = spectral_norm_estimate(Ad)
    else:
        raise ValueError(f"trainer.stability.kind: unknown {kind!r}; known: radius, norm")
    return torch.clamp(s - target, min=0.0), s


def spectral_summary(
    A: np.ndarray, constant_index: int | None, C: np.ndarray | None = None, K: int = 0
) -> dict:
    """rho(A), rho(A') (without the constant's eigenvalue), ||A||_2, ||C A^k||_2 (k = 0..K) of a fitted A."""
    A = np.asarray(A, dtype=np.float64)
    out = {
        "spectral_radius": float(np.abs(np.linalg.eigvals(A)).max()),
        "norm_A": float(np.linalg.norm(A, 2)),
    }
    if constant_index is not None:
        keep = [i for i in range(A.shape[0]) if i != constant_index]
        Ad = A[np.ix_(keep, keep)]
    else:
        Ad = A
    out["spectral_radius_dynamic"] = float(np.abs(np.linalg.eigvals(Ad)).max()) if Ad.size else 0.0
    if C is not None:
        norms, P = [], np.asarray(C, dtype=np.float64)
        for _ in range(K + 1):
            norms.append(float(np.linalg.norm(P, 2)))
            P = P @ A
        out["norm_CA"] = norms
    return out
