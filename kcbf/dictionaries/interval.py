"""Midpoint-radius interval arithmetic (torch, float64) and a branch-and-bound certificate of sup ||J(x)||_2
over a box, for the learned dictionaries' Lipschitz constants.

An `Interval` is a pair (mid, rad) of equal-shape tensors, rad >= 0, standing for every value in
[mid - rad, mid + rad] elementwise. The operations below return enclosures: every value the exact operation
can take on operands in the input intervals lies in the output interval (for `+`, products, products with a
constant matrix, monotone functions and cos / sin, whose extrema inside the interval are found). They are
evaluated in float64 without directed rounding: the rounding error of each operation is ~1e-16 relative to
the magnitudes involved, which the certificates cover by inflating their result by `ROUNDING` (1e-9
relative), as the spectral-norm certificates of `kcbf.dictionaries.neural` do.

`certify_sup_norm` bounds S = sup_{x in box} ||J(x)||_2 for a Jacobian J given as a point evaluation and an
interval evaluation over a cell. Per cell C with centre c and interval enclosure [Jm - Jr, Jm + Jr] of J
over C,

    sup_{x in C} ||J(x)||_2 <= U(C) = min( || |Jm| + Jr ||_2 ,  ||J(c)||_2 + || |Jm - J(c)| + Jr ||_F ),

(the first since ||M||_2 <= || |M| ||_2 <= ||N||_2 for 0 <= |M| <= N entrywise, the second by the triangle
inequality and ||.||_2 <= ||.||_F), while ||J(c)||_2 <= S is a lower bound. Cells whose U exceeds the best
lower bound by more than `tol` are bisected along their widest side (relative to the box) until the
certified max U is within `tol` of the lower bound or the cell budget is spent. On a convex box the
Lipschitz constant of a C^1 map is sup ||J||, so the result certifies it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

ROUNDING = 1.0 + 1e-9


@dataclass
class Interval:
    """Elementwise intervals [mid - rad, mid + rad] (tensors of one shape, rad >= 0)."""

    mid: torch.Tensor
    rad: torch.Tensor

    @classmethod
    def from_bounds(cls, lo: torch.Tensor, hi: torch.Tensor) -> Interval:
        return cls((lo + hi) / 2, (hi - lo).clamp_min(0.0) / 2)

    @classmethod
    def point(cls, x: torch.Tensor) -> Interval:
        return cls(x, torch.zeros_like(x))

    @property
    def lo(self) -> torch.Tensor:
        return self.mid - self.rad

    @property
    def hi(self) -> torch.Tensor:
        return self.mid + self.rad

    def __add__(self, other: Interval) -> Interval:
        return Interval(self.mid + other.mid, self.rad + other.rad)

    def __mul__(self, other: Interval) -> Interval:
        """Elementwise product (broadcasting)."""
        m = self.mid * other.mid
        r = self.mid.abs() * other.rad + self.rad * other.mid.abs() + self.rad * other.rad
        return Interval(m, r)

    def scale(self, c: torch.Tensor) -> Interval:
        """Elementwise product with a constant (broadcasting)."""
        return Interval(self.mid * c, self.rad * c.abs())

    def __getitem__(self, idx) -> Interval:
        return Interval(self.mid[idx], self.rad[idx])

    def reshape(self, *shape) -> Interval:
        return Interval(self.mid.reshape(*shape), self.rad.reshape(*shape))

    def abs_max(self) -> torch.Tensor:
        """max |value| over the interval, elementwise."""
        return self.mid.abs() + self.rad


def cat(parts: list[Interval], dim: int) -> Interval:
    return Interval(torch.cat([p.mid for p in parts], dim), torch.cat([p.rad for p in parts], dim))


def linear(x: Interval, W: torch.Tensor, b: torch.Tensor | None = None) -> Interval:
    """x @ W^T + b for x (..., in) -> (..., out)."""
    m = x.mid @ W.T
    if b is not None:
        m = m + b
    return Interval(m, x.rad @ W.abs().T)


def left_matmul(W: torch.Tensor, x: Interval) -> Interval:
    """W @ x for x (..., in, k) -> (..., out, k) (a Jacobian through a linear layer)."""
    return Interval(torch.matmul(W, x.mid), torch.matmul(W.abs(), x.rad))


def monotone(x: Interval, fn: Callable[[torch.Tensor], torch.Tensor]) -> Interval:
    """fn(x) for a non-decreasing fn."""
    return Interval.from_bounds(fn(x.lo), fn(x.hi))


def _cos_range(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact range of cos on [lo, hi] (elementwise): the endpoints, and +-1 where a multiple of pi lies
    inside."""
    a, b = torch.cos(lo), torch.cos(hi)
    top = torch.maximum(a, b)
    bot = torch.minimum(a, b)
    wide = (hi - lo) >= 2 * math.pi
    # k even: a maximum at 2 pi k; k odd: a minimum at pi k
    k_max = torch.ceil(lo / (2 * math.pi))
    has_max = wide | (2 * math.pi * k_max <= hi)
    k_min = torch.ceil((lo - math.pi) / (2 * math.pi))
    has_min = wide | (2 * math.pi * k_min + math.pi <= hi)
    top = torch.where(has_max, torch.ones_like(top), top)
    bot = torch.where(has_min, -torch.ones_like(bot), bot)
    return bot, top


def cos(x: Interval) -> Interval:
    return Interval.from_bounds(*_cos_range(x.lo, x.hi))


def sin(x: Interval) -> Interval:
    return Interval.from_bounds(*_cos_range(x.lo - math.pi / 2, x.hi - math.pi / 2))


def tanh_with_slope(a: Interval) -> tuple[Interval, Interval]:
    """tanh(a) and tanh'(a) = 1 - tanh(a)^2 over the interval: tanh is increasing, its slope is largest at
    the point of the interval nearest 0 and smallest at the farthest endpoint."""
    lo, hi = a.lo, a.hi
    val = Interval.from_bounds(torch.tanh(lo), torch.tanh(hi))
    near = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo.abs(), hi.abs()))
    far = torch.maximum(lo.abs(), hi.abs())
    slope = Interval.from_bounds(1 - torch.tanh(far) ** 2, 1 - torch.tanh(near) ** 2)
    return val, slope


def softplus_with_slope(a: Interval) -> tuple[Interval, Interval]:
    """softplus(a) and its slope sigmoid(a), both increasing."""
    sp = torch.nn.functional.softplus
    return monotone(a, sp), monotone(a, torch.sigmoid)


def cell_bound(J_c: torch.Tensor, J: Interval) -> torch.Tensor:
    """U(C) of the module docstring for a batch of cells: J_c (C, r, m) at the centres, J (C, r, m) the
    enclosures over the cells -> (C,)."""
    entry = torch.linalg.matrix_norm(J.abs_max(), ord=2)
    dev = torch.linalg.matrix_norm((J.mid - J_c).abs() + J.rad, ord="fro")
    return torch.minimum(entry, torch.linalg.matrix_norm(J_c, ord=2) + dev)


def certify_sup_norm(
    point: Callable[[torch.Tensor], torch.Tensor],
    enclosure: Callable[[torch.Tensor, torch.Tensor], Interval],
    lo: torch.Tensor,
    hi: torch.Tensor,
    tol: float = 0.02,
    max_cells: int = 20_000,
    chunk: int = 4096,
) -> dict:
    """A certified upper bound of sup_{x in [lo, hi]} ||J(x)||_2 by bisection (module docstring).

    Args:
        point: x (C, m) -> J(x) (C, r, m') at points.
        enclosure: (lo, hi) (C, m) each -> `Interval` (C, r, m') enclosing J over each cell.
        lo: (m,) lower corner of the box (only the coordinates J depends on).
        hi: (m,) upper corner.
        tol: stop when the certified bound is within this relative gap of the best lower bound.
        max_cells: cell evaluations allowed in all (each bisection round evaluates the new cells).
        chunk: cells evaluated per batch.

    Returns:
        {"upper": certified sup (inflated by ROUNDING), "lower": the largest ||J(c)|| seen (a lower bound of
        the sup), "cells": cells evaluated, "converged": the gap closed to `tol`}.
    """
    lo = torch.as_tensor(lo, dtype=torch.float64)
    hi = torch.as_tensor(hi, dtype=torch.float64)
    width = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    cl, ch = lo[None].clone(), hi[None].clone()
    lower, retired, used, converged = 0.0, 0.0, 0, False

    def evaluate(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        U, low = [], []
        for i in range(0, a.shape[0], chunk):
            aa, bb = a[i : i + chunk], b[i : i + chunk]
            Jc = point((aa + bb) / 2)
            U.append(cell_bound(Jc, enclosure(aa, bb)))
            low.append(torch.linalg.matrix_norm(Jc, ord=2))
        return torch.cat(U), torch.cat(low)

    with torch.no_grad():
        while True:
            U, low = evaluate(cl, ch)
            used += cl.shape[0]
            lower = max(lower, float(low.max()))
            keep = U > lower * (1 + tol)
            if bool((~keep).any()):
                retired = max(retired, float(U[~keep].max()))
            if not bool(keep.any()):
                converged = True
                break
            cl, ch, U = cl[keep], ch[keep], U[keep]
            if used + 2 * cl.shape[0] > max_cells:
                retired = max(retired, float(U.max()))
                break
            # bisect every remaining cell along its widest side (relative to the box)
            j = torch.argmax((ch - cl) / width, dim=1)
            rows = torch.arange(cl.shape[0], device=cl.device)
            midpt = (cl[rows, j] + ch[rows, j]) / 2
            left_h, right_l = ch.clone(), cl.clone()
            left_h[rows, j] = midpt
            right_l[rows, j] = midpt
            cl, ch = torch.cat((cl, right_l)), torch.cat((left_h, ch))
    return {"upper": retired * ROUNDING, "lower": lower, "cells": used, "converged": converged}
