"""Certified flow gains of smooth and piecewise-smooth sampled closed loops by interval arithmetic (issue 15).

What is certified. The sampled backup flow the data record: x_{i+1} = snap(step(x_i, pi(x_i), ts)), the
system's own `step` (the base RK4 step of f + g u, or a closed form a system writes, e.g. the Dubins car's
exact zero-order hold) and the policy's `__call__` and `snap`, exactly as written in torch, evaluated in
interval arithmetic with first derivatives (`kcbf.bounds.intervals`); Phi_k is n_inner k such steps.
Floating-point rounding is not included (~1e-15 relative per operation).

Region and symmetry. The distance coordinates j of the symmetry range over a box X0 (the anchors' box); the
other coordinates are set to 0. That is what the bound needs: the flow commutes with the symmetry, which fixes
the distance coordinates and acts on the bounded output by isometries (translations, rotations), so
||Phi_k(x)[C] - Phi_k(y)[C]|| for x, y agreeing outside the distance coordinates does not depend on them.

Cells. X0 is cut into a grid of cells. On each cell an Interval with the cell's extent and the derivative e_j
along every distance coordinate is pushed through the n_inner K steps: value enclosures and enclosures of
D_k = dPhi_k/dx_j over the whole cell. A cell is *broken* from the first step on which some comparison of the
code (a branch: `where`, the stop rule) or `sign` was undetermined on it: the map may jump there, and only its
value enclosure is used. Continuous kinks (abs, clamp, max, min) keep the derivative (Clarke's hull).

Theorem used. Let x, y in X0 differ in coordinate j only; the segment between them lies in a line of cells
along j. On a smooth cell c, Phi_k is C^1 (piecewise C^1 and continuous) along the segment, so the part of the
segment in c contributes at most g_c |part| with g_c = sup ||D_k[C]|| over c (the norm of the entries' largest
magnitudes); on a broken cell the part contributes at most b_c = ||(hi - lo)[C]|| (any two points of the
cell). With G_kj >= every smooth g_c, ||Phi_k(y)[C] - Phi_k(x)[C]|| <= G_kj |y_j - x_j| + J_kj, where J_kj is
the largest, over windows of consecutive cells on a line, of the broken end cells' b_c plus the interior
cells' excess over G_kj h (b_c - G_kj h for broken, (g_c - G_kj) h <= 0 for smooth ones): computed exactly by
a scan along each line (Kadane). G_kj = (1 + rho) max g_c: the margin rho lets smooth cells pay for the
broken ones between them, so jumps that recur (the Dubins stop rule: every a_max ts of initial speed the stop
moves by one inner step) are not summed along long segments. Several coordinates: the staircase through the
box's corners, jump_k = sum_j J_kj.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.bounds.intervals import Interval, UnsupportedOperation, evaluate, interval_matmul, seed_box

__all__ = ["NotCertifiable", "certify_smooth_loop", "interval_region"]


class NotCertifiable(ValueError):
    """The interval certifier does not apply to this closed loop (the message says why)."""


def interval_region(starts: np.ndarray, dcoords, periods, region: dict, max_dims: int):
    """The box X0 of the distance coordinates the certificate covers: the anchors' box, widened to
    `region` -> (lo, hi) (n,) each, +-inf outside the distance coordinates.

    Raises:
        NotCertifiable: no distance coordinate, too many (the cells grow as cells ** (1 / c)), or a periodic
            one (the segment may wrap).
    """
    dcoords = tuple(int(j) for j in dcoords)
    if not dcoords:
        raise NotCertifiable("the symmetry has no distance coordinate")
    if len(dcoords) > int(max_dims):
        raise NotCertifiable(f"{len(dcoords)} distance coordinates (bound.interval.max_dims = {max_dims})")
    periodic = [j for j, P in zip(dcoords, periods, strict=True) if P > 0]
    if periodic:
        raise NotCertifiable(f"distance coordinate {periodic[0]} is periodic (a segment may wrap)")
    n = starts.shape[1]
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    for j in dcoords:
        a, b = float(starts[:, j].min()), float(starts[:, j].max())
        if j in region:
            a, b = min(a, region[j][0]), max(b, region[j][1])
        lo[j], hi[j] = a, b
    return lo, hi


def certify_smooth_loop(
    policy: BackupPolicy,
    ts: float,
    n_inner: int,
    K: int,
    coords: tuple[int, ...],
    components: tuple[int, ...],
    box_lo: np.ndarray,
    box_hi: np.ndarray,
    cells: int = 4096,
    rho: float = 0.02,
    chunk: int = 8192,
    kinks: str = "hull",
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Certified flow gains of the policy's sampled closed loop on the box (module docstring).

    Args:
        policy: the backup policy; its system's `step` and its `__call__` / `snap` are evaluated on intervals.
        ts: the inner zero-order-hold step (s).
        n_inner: inner steps per recorded step.
        K: recorded steps.
        coords: the distance coordinates (x and y may differ in them).
        components: the bounded output.
        box_lo: (n,) the lower corner of the box X0 (finite on `coords`).
        box_hi: (n,) its upper corner.
        cells: the grid's cells in all (cells ** (1 / len(coords)) per coordinate, at least 2).
        rho: margin of the gains over the largest cell's sensitivity (module docstring).
        chunk: cells evaluated together.
        kinks: "hull" (a clamp / max / min kink inside a box: the hull of both derivatives) or "split" (two
            branches, each with its own derivative: tighter where a loop saturates, slower).

    Returns:
        gains (K+1, len(coords)), jump (K+1,) with ||Phi_k(x)[C] - Phi_k(y)[C]|| <= sum_j gains[k, j]
        |x_j - y_j| + jump[k] for x, y in X0 agreeing elsewhere, and a summary (plain values).

    Raises:
        NotCertifiable: an operation the interval arithmetic does not enclose (named), or enclosures that
            are not finite (the intervals blew up: a cell too wide for the horizon, or a division by an
            interval around 0).
    """
    t0 = time.perf_counter()
    if kinks not in ("hull", "split"):
        raise ValueError(f"bound.interval.kinks: must be hull or split, got {kinks!r}")
    system = policy.system
    n, c = system.n, len(coords)
    coords, comps = tuple(int(j) for j in coords), list(components)
    lo0, hi0 = np.asarray(box_lo, dtype=np.float64), np.asarray(box_hi, dtype=np.float64)
    if not (np.isfinite(lo0[list(coords)]).all() and np.isfinite(hi0[list(coords)]).all()):
        raise NotCertifiable("the box is not finite on the distance coordinates")
    per = max(2, int(math.floor(cells ** (1.0 / c) + 1e-9)))
    edges = [np.linspace(lo0[j], hi0[j], per + 1) for j in coords]
    h = np.array([e[1] - e[0] for e in edges])
    grid = np.meshgrid(*[np.arange(per)] * c, indexing="ij")
    idx = np.stack([g.reshape(-1) for g in grid], axis=1)  # (M, c) cell indices
    M = idx.shape[0]
    lo = np.zeros((M, n))
    hi = np.zeros((M, n))
    for col, j in enumerate(coords):
        lo[:, j], hi[:, j] = edges[col][idx[:, col]], edges[col][idx[:, col] + 1]

    def one_step(x):
        return policy.snap(system.step(x, policy(x), ts), ts)

    gain = np.zeros((K + 1, M, c))  # sup ||D_k[C] e_j|| over the cell (smooth cells)
    diam = np.zeros((K + 1, M))  # ||width[C]|| of the hull of the cell's boxes
    broken = np.zeros((K + 1, M), dtype=bool)
    n_boxes = 0
    for s0 in range(0, M, int(chunk)):
        sl = slice(s0, min(M, s0 + int(chunk)))
        B = sl.stop - sl.start
        x = seed_box(torch.from_numpy(lo[sl]), torch.from_numpy(hi[sl]), coords)
        centre = Interval((x.lo + x.hi) / 2)  # the cells' centres (points), for the mean-value form
        radius = torch.from_numpy(h / 2)  # (c,)
        owner = torch.arange(B)  # the cell each box belongs to (a broken cell's image is a union of boxes)
        cell_broken = torch.zeros(B, dtype=torch.bool)
        gain[0, sl], diam[0, sl] = _record(x, owner, B, comps)
        with torch.no_grad():
            for k in range(1, K + 1):
                for _ in range(int(n_inner)):
                    # the one-step Jacobian over each box (seeded with the identity), then D <- J D as an
                    # interval matrix product: derivatives pushed through the step's own operations instead
                    # would meet each entry of D many times in one step (dependency) and blow up
                    try:
                        y, o, jmp = evaluate(one_step, seed_box(x.lo, x.hi), split_kinks=kinks == "split")
                    except UnsupportedOperation as err:
                        raise NotCertifiable(str(err)) from err
                    Jlo, Jhi = (y.dlo, y.dhi) if y.dlo is not None else (torch.zeros(y.shape[0], n, n),) * 2
                    x = Interval(y.lo, y.hi, *interval_matmul(Jlo, Jhi, x.dlo[o], x.dhi[o]))
                    owner = owner[o]
                    cell_broken[owner[jmp]] = True
                    centre = Interval(evaluate(one_step, centre)[0].lo)
                    x = _mean_value(x, owner, cell_broken, centre.lo, radius)
                    x, owner = _merge(x, owner, B, cell_broken)
                gain[k, sl], diam[k, sl] = _record(x, owner, B, comps)
                broken[k, sl] = cell_broken.numpy()
                ok = np.isfinite(diam[k, sl]).all() and np.isfinite(gain[k, sl][~broken[k, sl]]).all()
                if not ok:
                    raise NotCertifiable(f"the interval enclosures are not finite at k = {k} (cells too "
                                         f"wide, or a division by an interval around 0)")
        n_boxes = max(n_boxes, int(x.shape[0]))
    G = np.zeros((K + 1, c))
    J = np.zeros((K + 1, c))
    shape = (per,) * c
    for k in range(K + 1):
        for col in range(c):
            smooth = ~broken[k]
            g_max = float(gain[k, smooth, col].max()) if smooth.any() else 0.0
            G[k, col] = (1 + float(rho)) * g_max
            if broken[k].any():
                J[k, col] = _largest_window(gain[k, :, col].reshape(shape), diam[k].reshape(shape),
                                            broken[k].reshape(shape), G[k, col], h[col], col)
    summary = {
        "cells": int(M),
        "cells_per_coordinate": int(per),
        "cell_width": h.tolist(),
        "rho": float(rho),
        "kinks": kinks,
        "broken_cells_at_K": int(broken[-1].sum()),
        "boxes_at_K": int(n_boxes),
        "certify_s": time.perf_counter() - t0,
    }
    return G, J.sum(axis=1), summary


def _record(x: Interval, owner: torch.Tensor, B: int, comps: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per cell: (sup over the cell of ||D[C] e_j|| per direction (B, c), ||width[C]|| of the hull of its
    boxes (B,)); a broken cell's derivative is not used."""
    mag = torch.maximum(x.dlo.abs(), x.dhi.abs())[:, comps, :]  # (R, p, c)

    def per_cell(values: torch.Tensor, fill: float, how: str) -> torch.Tensor:
        out = torch.full((B, values.shape[1]), fill, dtype=torch.float64)
        return out.scatter_reduce_(0, owner[:, None].expand_as(values), values, how)

    g = per_cell(torch.linalg.vector_norm(mag, dim=1), 0.0, "amax")
    lo = per_cell(x.lo[:, comps], math.inf, "amin")
    hi = per_cell(x.hi[:, comps], -math.inf, "amax")
    return g.numpy(), torch.linalg.vector_norm(hi - lo, dim=1).numpy()


def _mean_value(x: Interval, owner, cell_broken, centre: torch.Tensor, radius: torch.Tensor) -> Interval:
    """Intersect the box of every smooth cell with its mean-value form Phi(centre) + D [-r, r] (the
    natural interval extension suffers from dependency, e.g. sin(w) / w; the mean-value form does not)."""
    rows = ~cell_broken[owner]
    if not bool(rows.any()):
        return x
    # the segment from the centre to a point may cross kinks: the largest |D| over all the cell's boxes
    mag = torch.maximum(x.dlo.abs(), x.dhi.abs()).flatten(1)  # (R, n c)
    cell = torch.zeros(int(owner.max()) + 1, mag.shape[1], dtype=torch.float64)
    cell = cell.scatter_reduce_(0, owner[:, None].expand_as(mag), mag, "amax")
    rad = cell[owner[rows]].reshape(-1, *x.dlo.shape[1:]) @ radius
    cen = centre[owner[rows]]
    lo, hi = x.lo.clone(), x.hi.clone()
    lo[rows] = torch.maximum(lo[rows], cen - rad)
    hi[rows] = torch.minimum(hi[rows], cen + rad)
    return Interval(lo, hi, x.dlo, x.dhi)


def _merge(x: Interval, owner: torch.Tensor, B: int, cell_broken: torch.Tensor, cap: int = 8
           ) -> tuple[Interval, torch.Tensor]:
    """Replace overlapping boxes of a broken cell by their hull (boxes that share points are one region of
    the image; the branches worth keeping apart, such as stopped and still moving, do not overlap), and all
    the boxes of a cell by their hull once it has more than `cap` of them. A smooth cell's boxes (the
    branches of its kinks) are kept apart otherwise: each keeps its own derivative. Both are sound (a hull
    holds what it replaces), only looser."""
    R = x.shape[0]
    if R == B:
        return x, owner
    counts = torch.bincount(owner, minlength=B)
    lo, hi = x.lo.clone(), x.hi.clone()
    dlo, dhi = x.dlo.clone(), x.dhi.clone()
    alive = torch.ones(R, dtype=torch.bool)
    full = counts > cap
    if bool(full.any()):  # one box per such cell: the hull, in the cell's first row
        rows = full[owner]
        first = torch.full((B,), R, dtype=torch.long).scatter_reduce_(0, owner, torch.arange(R), "amin")
        for a, how in ((lo, "amin"), (hi, "amax"), (dlo, "amin"), (dhi, "amax")):
            flat = a.reshape(R, -1)
            red = flat[first.clamp(max=R - 1)].clone()
            red.scatter_reduce_(0, owner[rows][:, None].expand(-1, flat.shape[1]), flat[rows], how)
            flat[first[full]] = red[full]
        alive &= ~rows | (torch.arange(R) == first[owner])
    for cell in torch.nonzero((counts > 1) & cell_broken & ~full).flatten().tolist():
        rows = torch.nonzero(owner == cell).flatten().tolist()
        changed = True
        while changed:
            changed = False
            for a_i in range(len(rows)):
                for b_i in range(a_i + 1, len(rows)):
                    a, b = rows[a_i], rows[b_i]
                    if bool((torch.maximum(lo[a], lo[b]) <= torch.minimum(hi[a], hi[b])).all()):
                        lo[a], hi[a] = torch.minimum(lo[a], lo[b]), torch.maximum(hi[a], hi[b])
                        dlo[a], dhi[a] = torch.minimum(dlo[a], dlo[b]), torch.maximum(dhi[a], dhi[b])
                        alive[b] = False
                        rows.pop(b_i)
                        changed = True
                        break
                if changed:
                    break
    keep = torch.nonzero(alive).flatten()
    return Interval(lo[keep], hi[keep], dlo[keep], dhi[keep]), owner[keep]


def _largest_window(gain, diam, broken, G: float, h: float, axis: int) -> float:
    """max over lines along `axis` and windows a <= b of end(a) [+ sum_{a<c<b} interior(c) + end(b)], with
    end = b_c on broken cells (0 on smooth ones) and interior = b_c - G h (broken) or (g_c - G) h (smooth)."""
    end = np.moveaxis(np.where(broken, diam, 0.0), axis, -1).reshape(-1, gain.shape[axis])
    inner = np.moveaxis(np.where(broken, diam - G * h, (gain - G) * h), axis, -1).reshape(end.shape)
    best = end.max(axis=1)
    run = np.full(end.shape[0], -np.inf)  # max over a < b of end(a) + sum_{a<c<b} inner(c)
    for b in range(end.shape[1]):
        best = np.maximum(best, run + end[:, b])
        run = np.maximum(run + inner[:, b], end[:, b])
    return float(max(best.max(), 0.0))
