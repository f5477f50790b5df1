"""Compiled one-state error bound (`kcbf._jit`): `ErrorBound.evaluate_np` at one state, given its candidate
anchors, in one call instead of a dozen numpy calls.

The formulas of `ErrorBound._evaluate_one`, candidate by candidate: the anchor's recorded relative future
carried to x by the symmetry (`Symmetry.kernel_spec`), its distance to the prediction, plus the flow term
sum_j G_kj |x_j - xa_j| + jump_k over the distance coordinates (periodic ones wrapped to about [-P/2, P/2]);
the bound is the smallest over the candidates (a NaN candidate counts as +inf) and mu the smallest weighted
distance. Equal to the numpy path to rounding (sqrt of the sum of squares instead of hypot).
"""

from __future__ import annotations

import math

import numpy as np

from kcbf._jit import njit


@njit
def bound_one(x, xs_c, idx, rel_future, anchor_d, dcoords, periods, gains, jump, weights, heading, shift_out,
              shift_coord, carried, dist, e):  # pragma: no cover - compiled (tests call it compiled)
    """The bound at one state.

    Args:
        x: (n,) the state. xs_c: (K+1, p) the prediction's bounded components. idx: (C,) candidate anchors.
        rel_future: (N, K+1, p) the anchors' relative futures. anchor_d: (N, c) the anchors' distance
        coordinates. dcoords: (c,) their indices in x. periods: (c,) their periods (0: not periodic).
        gains: (K+1, c). jump: (K+1,). weights: (c,) the weights of mu.
        heading, shift_out, shift_coord: the symmetry (`Symmetry.kernel_spec`).
        carried: (p,) and dist: (c,) scratch. e: (K+1,) output, the bound.

    Returns:
        mu, or -1.0 when x or the prediction is not finite (e is then not written: the numpy path answers).
    """
    K1, p = xs_c.shape
    c = dcoords.shape[0]
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return -1.0
    for k in range(K1):
        for i in range(p):
            if not math.isfinite(xs_c[k, i]):
                return -1.0
        e[k] = math.inf
    cth, sth = 1.0, 0.0
    if heading >= 0:
        cth, sth = math.cos(x[heading]), math.sin(x[heading])
    mu = math.inf
    for ci in range(idx.shape[0]):
        a = idx[ci]
        w = 0.0
        for j in range(c):
            d = x[dcoords[j]] - anchor_d[a, j]
            P = periods[j]
            if P > 0:
                d = d - P * math.floor(d / P + 0.5)
            d = abs(d)
            dist[j] = d
            w += d * weights[j]
        if w < mu:
            mu = w
        for k in range(K1):
            flow = 0.0
            for j in range(c):
                flow += dist[j] * gains[k, j]
            flow += jump[k]
            for i in range(p):
                carried[i] = rel_future[a, k, i]
            if heading >= 0:  # rel Rz(theta)^T on the first two components
                r0, r1 = carried[0], carried[1]
                carried[0] = r0 * cth - r1 * sth
                carried[1] = r0 * sth + r1 * cth
            for s in range(shift_out.shape[0]):
                carried[shift_out[s]] += x[shift_coord[s]]
            sq = 0.0
            for i in range(p):
                diff = carried[i] - xs_c[k, i]
                sq += diff * diff
            total = math.sqrt(sq) + flow
            if total < e[k]:  # NaN never replaces: fmin's "NaN as +inf"
                e[k] = total
    return mu


@njit
def line_query(sorted_values, order, q, k, idx):  # pragma: no cover - compiled
    """The k nearest of points on a line to q, as `kcbf.bounds.error_bound._LineIndex.query` answers them.

    Args:
        sorted_values: (N,) the points' values, ascending. order: (N,) their indices. q: the query (finite).
        k: 1 <= k <= N. idx: (k,) output, the indices of the k nearest, nearest first.

    Returns:
        False when ties make the answer depend on a tree's search order (idx is then not meaningful).
    """
    N = sorted_values.shape[0]
    i = np.searchsorted(sorted_values, q)  # side="left", as bisect_left
    lo = max(0, i - k - 1)
    hi = min(N, i + k + 1)
    L = hi - lo
    d2 = np.empty(L)
    for t in range(L):
        a = sorted_values[lo + t]
        d2[t] = (a - q) * (a - q)
    rank = np.argsort(d2, kind="mergesort")  # stable, as Python's sorted
    if L > k and d2[rank[k - 1]] == d2[rank[k]]:
        return False
    if k > 1 and d2[rank[0]] == d2[rank[1]]:
        return False
    for t in range(k):
        idx[t] = order[lo + rank[t]]
    return True


@njit
def bound_one_line(x, xs_c, sorted_values, order, line_coord, line_weight, idx, rel_future, anchor_d, dcoords,
                   periods, gains, jump, weights, heading, shift_out, shift_coord, carried, dist,
                   e):  # pragma: no cover - compiled
    """`line_query` at x[line_coord] * line_weight into idx, then `bound_one`. Returns what `bound_one`
    returns, or -2.0 when the line query met a tie (the caller asks the tree)."""
    q = x[line_coord] * line_weight
    if not math.isfinite(q):
        return -1.0
    if not line_query(sorted_values, order, q, idx.shape[0], idx):
        return -2.0
    return bound_one(x, xs_c, idx, rel_future, anchor_d, dcoords, periods, gains, jump, weights, heading,
                     shift_out, shift_coord, carried, dist, e)
