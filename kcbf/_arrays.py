"""Small array helpers shared by the per-step paths."""

from __future__ import annotations

import math

import numpy as np


def as_index(cols) -> slice | list[int]:
    """Columns to index an axis with: a slice when they are consecutive and ascending (indexing gives a view,
    no copy), else the list of them."""
    cols = [int(c) for c in cols]
    if cols and cols == list(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return cols


def all_finite(*arrays: np.ndarray) -> bool:
    """Whether every entry of the float arrays is finite, in one reduction each: a sum is finite only when
    every entry is (an inf or NaN entry makes it inf or NaN); only when a sum of finite entries overflowed
    does the exact test run."""
    add = np.add.reduce
    return all(math.isfinite(add(a, axis=None)) or bool(np.isfinite(a).all()) for a in arrays)
