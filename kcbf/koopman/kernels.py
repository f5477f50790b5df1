"""Compiled one-state prediction (`kcbf._jit`): C_x A^k times the lift's values and Jacobian, written straight
into the layouts the callers return, with the finiteness check folded in.

Both kernels take S (D, 1 + n): column 0 phi(x), column 1 + j d phi / dx_j (a dictionary's `stack_np` of
one state), and CAT (D, (K+1) n) = the rows of C_x A^k, k = 0..K, side by side (`KoopmanModel._CA_T`), so
that the innermost loop runs along contiguous memory and is vectorised by the compiler (measured against
three other loop orders and numpy's matmul on the Dubins model, D = 21, K = 16: 1.8-2.6 us against 2.5-8.5
us), and the zero entries of S are skipped (a Jacobian is sparse: each feature depends on few coordinates).
The sums run over the D features in order; BLAS may associate them differently: equal to rounding (a
skipped zero changes nothing: C_x A^k is finite; a NaN or inf in S propagates as in a matrix product).
"""

from __future__ import annotations

import math

import numpy as np

from kcbf._jit import njit


@njit
def _products(S, CAT):  # pragma: no cover - compiled
    """O (c, (K+1) n): O[q] = the rows of C_x A^k times S[:, q], k-major; the zero entries of S skipped."""
    D, R = CAT.shape
    c = S.shape[1]
    O = np.zeros((c, R))
    for d in range(D):
        for q in range(c):
            sq = S[d, q]
            if sq != 0.0:  # Jacobians are sparse (a feature depends on few coordinates): skip the zeros
                for r in range(R):
                    O[q, r] += sq * CAT[d, r]
    return O


@njit
def predict_one(S, CAT, xs, Q):  # pragma: no cover - compiled (tests call it compiled)
    """xs (K+1, n) = C_x A^k phi, Q (K+1, n, c - 1) = C_x A^k S[:, 1:] for S (D, c); returns whether every
    entry of both is finite."""
    O = _products(S, CAT)
    c, R = O.shape
    K1, n = xs.shape
    finite = True
    for k in range(K1):
        for i in range(n):
            r = k * n + i
            xs[k, i] = O[0, r]
            for q in range(1, c):
                Q[k, i, q - 1] = O[q, r]
    for q in range(c):
        for r in range(R):
            if not math.isfinite(O[q, r]):
                finite = False
    return finite


@njit
def predict_many(S, CAT, xs, Q):  # pragma: no cover - compiled (tests call it compiled)
    """`predict_one` of each state b: xs (B, K+1, n), Q (B, K+1, n, c - 1) from S (D, c, B) (a dictionary's
    `stack_np`: the states last); returns whether every entry is finite."""
    finite = True
    for b in range(S.shape[2]):
        if not predict_one(S[:, :, b], CAT, xs[b], Q[b]):
            finite = False
    return finite


@njit
def predict_directions_one(S, CAT, right, xs, Qr):  # pragma: no cover - compiled
    """xs (K+1, n) = C_x A^k phi, Qr (K+1, n, c) = (C_x A^k dphi/dx) right for right (n, c), associated as
    the numpy path of one state does (C_x A^k dphi/dx first). Returns whether xs, C_x A^k dphi/dx and Qr are
    finite."""
    O = _products(S, CAT)
    R = O.shape[1]
    K1, n = xs.shape
    c = right.shape[1]
    finite = True
    for q in range(O.shape[0]):
        for r in range(R):
            if not math.isfinite(O[q, r]):
                finite = False
    for k in range(K1):
        for i in range(n):
            r = k * n + i
            xs[k, i] = O[0, r]
            for q in range(c):
                s = 0.0
                for j in range(n):
                    s += O[1 + j, r] * right[j, q]
                Qr[k, i, q] = s
                if not math.isfinite(s):
                    finite = False
    return finite
