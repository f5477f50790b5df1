"""Small array helpers shared by the per-step paths."""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.blas import ddot

_F64 = np.dtype(np.float64)


def as_index(cols) -> slice | list[int]:
    """Columns to index an axis with: a slice when they are consecutive and ascending (indexing gives a view,
    no copy), else the list of them."""
    cols = [int(c) for c in cols]
    if cols and cols == list(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return cols


def all_finite(*arrays: np.ndarray) -> bool:
    """Whether every entry of the float arrays is finite, in one dot product each.

    a . a is finite only when every entry is (an inf or NaN entry makes it inf or NaN; no term is negative);
    only when it overflowed (entries beyond ~1e154) does the exact test run. The dot product is BLAS's ddot
    for float64 (a third of a numpy reduction, and no floating-point warning when it overflows).

    Args:
        *arrays: float arrays of any shape.

    Returns:
        Whether all their entries are finite.
    """
    for a in arrays:
        v = a if a.ndim == 1 else a.reshape(-1)
        if not v.size:
            continue
        d = ddot(v, v) if v.dtype is _F64 or v.dtype == _F64 else float(v @ v)  # `is`: the common case, fast
        if not (math.isfinite(d) or bool(np.isfinite(v).all())):
            return False
    return True
