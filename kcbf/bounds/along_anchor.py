"""Certified first-order remainders along anchors' trajectories by interval arithmetic (issue 15, prototype).

What is certified. For a sampled closed loop x_{i+1} = step(x_i) (one inner step, a torch function of (B, n)
rows, evaluated unchanged on `kcbf.bounds.intervals.Interval`s) and an anchor x_a, let Phi_k be n_inner k
steps, B_0 the box x_a + [-r, r] in the coordinates `coords` (the other coordinates equal to x_a's) and S_k
any (p, c) matrix (by default the derivative of Phi_k[C] at x_a in the coordinates `coords`). Then for every
x in B_0

    ||Phi_k(x)[C] - Phi_k(x_a)[C] - S_k (x - x_a)[coords]||_2 <= sum_j slope[k, j] |x_j - x_a,j|,

slope[k, j] = || sup over D in D_k of |D[C, j] - S_k[:, j]| ||_2 (entrywise sup, then the column's 2-norm),
with D_k an interval matrix enclosing dPhi_k / dx[coords] over all of B_0 (mean-value theorem on the segment
from x_a to x, which lies in the convex B_0). No second derivatives are needed.

How D_k is obtained (a per-step mean-value form). B_i encloses Phi_i(B_0) and D_i encloses dPhi_i over B_0:
    J_i  = the one-step Jacobian enclosed over the box B_i (the step run on an Interval seeded with the
           identity: first derivatives through the step's own torch operations),
    D_{i+1} = J_i D_i. With J_i = Jc_i + [-Jr_i, Jr_i] (centre, radius), D_i = P_i + E_i: P_{i+1} = Jc_i P_i
           is a point matrix and E_{i+1} = Jc_i E_i + N_i with the fresh error N_i in [-Jr_i |D_i|, Jr_i
           |D_i|]. E_i is carried as a sum of point matrices times centred intervals, M [-E_s, E_s] + sum_l
           G_l [-N_l, N_l], the point matrices multiplied by Jc_i every step, and wrapped into one interval
           (|M| E_s + sum_l |G_l| N_l) only every `block` steps (default never: |G_l| is taken once, at the
           step that reads D): the plain interval product (method "direct") wraps every step, |Jc| instead
           of Jc, and compounds that over the horizon (on the quadrotor's final descent it is infinite by
           k = 50 at r = 1e-4; wrapped every 10 steps, k = 30 is 250x the unwrapped value).
    B_{i+1} = [step(B_i)] intersected with x_a,i+1 +- |D_{i+1}| r (the mean-value form around the anchor's
              own point trajectory x_a,i+1 = step(x_a,i): the box is re-centred on it every step).
By the chain rule dPhi_{i+1}(x) = J(Phi_i(x)) dPhi_i(x) with Phi_i(x) in B_i, so the recursion encloses.
Method "deferred" (`block` inner steps per block, default `n_inner`: one block per recorded step) keeps the
same sum but multiplies the generators by Jc once per block instead of every step: inside a block E_i is
enclosed by |M| [-E_s, E_s] + the block's own generators carried exactly, M the product of the block's Jc so
far and E_s the exact radius at the block's start; at the block's end its generators are wrapped into one
(their radius read there) and every older block's generator is multiplied by the block's product. Each block's
errors are wrapped once, over its own steps (the wrap is not carried forward, but the wider boxes it gives
widen the later Jacobian enclosures: on four quadrotor final-descent anchors, blocks of 10 inner steps gave
1.09x the exact slopes at k = 5 and 1.21x at k = 20); the cost falls from O(steps^2) matrix products (every
generator times every Jc) to O(steps block + (steps / block)^2), and memory from one generator per inner step
to one per block.
Saturations and other continuous kinks (clamp, max, abs) enter as Clarke hulls of the one-sided derivatives
(the mean-value inequality holds with them). A comparison undetermined on some box (a branch, a jump) makes
that anchor *broken* from then on: its slopes are +inf (derivatives say nothing across a jump).

Not included: floating-point rounding (~1e-15 relative per operation, as `kcbf.bounds.intervals`); the
point trajectory is this module's own evaluation of `step` (a recorded trajectory computed by the same step
agrees with it to rounding).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import torch

from kcbf.bounds.intervals import evaluate, interval_matmul, seed_box

__all__ = ["certify_along_anchor"]


def certify_along_anchor(
    step: Callable,
    x0: np.ndarray | torch.Tensor,
    radius: float | np.ndarray,
    n_inner: int,
    K: int,
    coords: tuple[int, ...] | list[int],
    components: tuple[int, ...] | list[int],
    S: np.ndarray | None = None,
    method: str = "blocks",
    block: int | None = None,
    max_branches: int = 8,
) -> dict:
    """Certified remainder slopes of the first-order flow term along each anchor's trajectory (module doc).

    Args:
        step: one inner step of the closed loop, torch (B, n) -> (B, n); it must run on Intervals.
        x0: (B, n) the anchors' starts.
        radius: half-widths of B_0 in `coords`: a number, (c,) or (B, c).
        n_inner: inner steps per recorded step.
        K: recorded steps (k = 0..K).
        coords: the c coordinates x may differ from x_a in.
        components: the p bounded output components C.
        S: (B, K+1, p, c) the linear part to measure against, or None: the derivative at the anchor (the
            centre of the enclosure over the point x_a).
        method: "blocks" (the sum form above, wrapped every `block` inner steps), "deferred" (the same sum,
            the generators multiplied once per `block` inner steps) or "direct" (the interval product J D
            every step: wraps, blows up over long horizons).
        block: "blocks": inner steps per wrapping (None: never; memory grows with the steps, n^2 per box and
            step); "deferred": inner steps per block (None: n_inner).
        max_branches: undetermined comparisons allowed per step (`kcbf.bounds.intervals.evaluate`).

    Returns:
        dict of numpy arrays: "slope" (B, K+1, c) (the bound above; +inf where broken or not finite),
        "states" (B, K+1, n) the anchor's point trajectory, "S" (B, K+1, p, c) the linear part used,
        "box_radius" (B, K+1, n) half-widths of the enclosure of Phi_k(B_0) around states, "d_width"
        (B, K+1) the largest width of D_k[C], "broken" (B, K+1) bool, and "seconds" (float).

    Raises:
        UnsupportedOperation: the step uses an operation the interval arithmetic does not enclose.
    """
    t0 = time.perf_counter()
    x0 = torch.as_tensor(np.asarray(x0, dtype=np.float64))
    B, n = x0.shape
    coords, comps = [int(j) for j in coords], [int(i) for i in components]
    c = len(coords)
    r = torch.as_tensor(np.broadcast_to(np.asarray(radius, dtype=np.float64), (B, c)).copy())
    if not bool((r >= 0).all()):
        raise ValueError("along_anchor: radius must be >= 0")
    # rows 0..B-1: the boxes; rows B..2B-1: the anchors' points (their derivative enclosures give S)
    lo = torch.cat([x0, x0]).clone()
    hi = lo.clone()
    lo[:B, coords] -= r
    hi[:B, coords] += r
    start = seed_box(lo, hi, coords)  # D_0: the identity in `coords`
    Dlo, Dhi = start.dlo, start.dhi
    xc = x0.clone()  # the anchors' point trajectories
    if method not in ("blocks", "direct", "deferred"):
        raise ValueError(f"along_anchor: method must be 'blocks', 'deferred' or 'direct', got {method!r}")
    blk = 0 if block is None else int(block)  # 0: never wrap
    dblk = int(n_inner) if block is None else int(block)  # "deferred": inner steps per block
    if method == "deferred" and dblk < 1:
        raise ValueError(f"along_anchor: block must be >= 1, got {block!r}")
    eye = torch.eye(n, dtype=torch.float64).expand(2 * B, n, n)
    Mblk, inb, old = eye, [], []  # "deferred": the block's product, its generators, the older blocks'
    Dstart = torch.zeros(2 * B, n, len(coords), dtype=torch.float64)  # |E| at the block's start
    P = Dlo.clone()  # D = P + Mb [-Er, Er] + sum_l G_l [-N_l, N_l] (method "blocks")
    Mb = torch.eye(n, dtype=torch.float64).expand(2 * B, n, n)
    Er = torch.zeros(2 * B, n, c, dtype=torch.float64)
    Dr = Er.clone()
    gens: list = []
    steps = 0
    rr = torch.cat([r, torch.zeros_like(r)])  # (2B, c)
    broken = torch.zeros(B, dtype=torch.bool)
    out_states = np.zeros((B, K + 1, n))
    out_D = np.zeros((2, 2 * B, K + 1, len(comps), c))  # lo, hi of D_k[C]
    out_rad = np.zeros((B, K + 1, n))
    out_broken = np.zeros((B, K + 1), dtype=bool)

    def record(k):
        out_states[:, k] = xc.numpy()
        out_D[0, :, k] = Dlo[:, comps].numpy()
        out_D[1, :, k] = Dhi[:, comps].numpy()
        out_rad[:, k] = torch.maximum(hi[:B] - xc, xc - lo[:B]).numpy()
        out_broken[:, k] = broken.numpy()

    record(0)
    with torch.no_grad():
        for k in range(1, int(K) + 1):
            for _ in range(int(n_inner)):
                y, owner, jumps = evaluate(step, seed_box(lo, hi), max_branches=max_branches)
                if y.shape[0] != 2 * B:  # branches: hull per row (values stay enclosed), derivative broken
                    ylo = torch.full((2 * B, n), math.inf, dtype=torch.float64)
                    yhi = torch.full((2 * B, n), -math.inf, dtype=torch.float64)
                    ylo = ylo.scatter_reduce(0, owner[:, None].expand(-1, n), y.lo, "amin")
                    yhi = yhi.scatter_reduce(0, owner[:, None].expand(-1, n), y.hi, "amax")
                    Jl, Jh = y.dfull()
                    jlo = torch.full((2 * B, n * n), math.inf, dtype=torch.float64).scatter_reduce(
                        0, owner[:, None].expand(-1, n * n), Jl.reshape(-1, n * n), "amin").reshape(-1, n, n)
                    jhi = torch.full((2 * B, n * n), -math.inf, dtype=torch.float64).scatter_reduce(
                        0, owner[:, None].expand(-1, n * n), Jh.reshape(-1, n * n), "amax").reshape(-1, n, n)
                else:
                    ylo, yhi = y.lo, y.hi
                    jlo, jhi = y.dfull()
                    owner = torch.arange(2 * B)
                hit = torch.zeros(2 * B, dtype=torch.bool)
                hit[owner[jumps]] = True
                broken |= hit[:B] | hit[B:]
                if method == "direct":
                    Dlo, Dhi = interval_matmul(jlo, jhi, Dlo, Dhi)
                elif method == "deferred":  # the sum form, products applied once per block (docstring)
                    Jc, Jr = (jlo + jhi) / 2, (jhi - jlo) / 2
                    Nr = Jr @ (P.abs() + Dr)
                    P = Jc @ P
                    Mblk = Jc @ Mblk
                    inb = [(Jc if G is None else Jc @ G, r_) for G, r_ in inb] + [(None, Nr)]
                    fresh = sum(r_ if G is None else G.abs() @ r_ for G, r_ in inb)  # this block's errors
                    Dr = Mblk.abs() @ Dstart + fresh
                    steps += 1
                    if steps % dblk == 0:  # the block's generators as one; the older ones carried exactly
                        old = [(Mblk if G is None else Mblk @ G, r_) for G, r_ in old] + [(None, fresh)]
                        Dstart = sum(r_ if G is None else G.abs() @ r_ for G, r_ in old)
                        Dr, Mblk, inb = Dstart, eye, []
                    Dlo, Dhi = P - Dr, P + Dr
                else:  # D = P + sum of point matrices times centred intervals (docstring)
                    Jc, Jr = (jlo + jhi) / 2, (jhi - jlo) / 2
                    Nr = Jr @ (P.abs() + Dr)  # (J - Jc) D, centred at 0
                    P = Jc @ P
                    Mb = Jc @ Mb
                    gens = [(Jc if G is None else Jc @ G, r_) for G, r_ in gens] + [(None, Nr)]
                    Dr = Mb.abs() @ Er + sum(r_ if G is None else G.abs() @ r_ for G, r_ in gens)
                    steps += 1
                    if blk > 0 and steps % blk == 0:  # wrap once per block
                        Er, Mb, gens = Dr, torch.eye(n, dtype=torch.float64).expand(2 * B, n, n), []
                    Dlo, Dhi = P - Dr, P + Dr
                xc = step(xc)
                mag = torch.maximum(Dlo.abs(), Dhi.abs())  # (2B, n, c)
                rad = (mag @ rr[:, :, None])[..., 0]  # (2B, n): |Phi_i(x) - Phi_i(x_a)| <= |D_i| r
                cen = torch.cat([xc, xc])
                lo = torch.maximum(ylo, cen - rad)
                hi = torch.minimum(yhi, cen + rad)
                if not bool((lo <= hi).all()):  # rounding only: keep a valid (degenerate) box
                    lo, hi = torch.minimum(lo, hi), torch.maximum(lo, hi)
            record(k)
    Dlo_k, Dhi_k = out_D[0, :B], out_D[1, :B]
    if S is None:
        S = 0.5 * (out_D[0, B:] + out_D[1, B:])
    S = np.asarray(S, dtype=np.float64)
    dev = np.maximum(np.abs(Dlo_k - S), np.abs(Dhi_k - S))  # (B, K+1, p, c)
    slope = np.linalg.norm(dev, axis=2)
    bad = out_broken | ~np.isfinite(slope).all(axis=2)
    slope[bad] = np.inf
    return {
        "slope": slope,
        "states": out_states,
        "S": S,
        "box_radius": out_rad,
        "d_width": (Dhi_k - Dlo_k).reshape(B, K + 1, -1).max(axis=2),
        "broken": out_broken,
        "seconds": time.perf_counter() - t0,
    }
