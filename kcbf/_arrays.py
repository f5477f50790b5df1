"""Small array helpers shared by the per-step paths."""

from __future__ import annotations


def as_index(cols) -> slice | list[int]:
    """Columns to index an axis with: a slice when they are consecutive and ascending (indexing gives a view,
    no copy), else the list of them."""
    cols = [int(c) for c in cols]
    if cols and cols == list(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return cols
