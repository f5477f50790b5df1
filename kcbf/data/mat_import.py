"""Import recorded trajectories stored in the authors' MATLAB layout: a cell array `X_train` of (L_i, n)
matrices (rows = samples every Ts), optionally `T_train` with the sample times."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.io

from kcbf.data.dataset import TrajectoryDataset


def load_mat_trajectories(path: str | os.PathLike, Ts: float | None = None, n: int | None = None,
                          key: str = "X_train") -> TrajectoryDataset:
    """Read `key` (cell (1, M) of (L_i, n)) into a `TrajectoryDataset`.

    Args:
        Ts: sampling period; inferred from `T_train` when omitted.
        n: expected state dimension (checked when given).

    Raises:
        ValueError: naming the index of a ragged-width, non-finite or too short trajectory.
    """
    path = Path(path)
    try:
        raw = scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises several types for corrupt files
        raise ValueError(f"data.path: cannot read MATLAB file {path}: {exc}") from exc
    if key not in raw:
        raise ValueError(f"data.path: {path} has no variable {key!r} (found {sorted(k for k in raw if k[0] != '_')})")
    cells = np.asarray(raw[key]).ravel()
    trajs = []
    for i, c in enumerate(cells):
        a = np.asarray(c, dtype=np.float64)
        if a.ndim != 2:
            raise ValueError(f"{key}[{i}]: expected an (L, n) matrix, got shape {a.shape}")
        if n is None:
            n = a.shape[1]
        if a.shape[1] != n:
            raise ValueError(f"{key}[{i}]: has {a.shape[1]} columns, expected n = {n}")
        if a.shape[0] < 2:
            raise ValueError(f"{key}[{i}]: has {a.shape[0]} samples, need at least 2")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{key}[{i}]: contains NaN or inf")
        trajs.append(a)
    if not trajs:
        raise ValueError(f"{key}: no trajectories in {path}")
    if Ts is None:
        if "T_train" not in raw:
            raise ValueError(f"data.Ts: {path} has no T_train; pass Ts explicitly")
        t = np.asarray(np.asarray(raw["T_train"]).ravel()[0], dtype=np.float64).ravel()
        Ts = float(np.round(np.median(np.diff(t)), 12))
    L = max(a.shape[0] for a in trajs)
    x = np.full((len(trajs), L, n), np.nan)
    for i, a in enumerate(trajs):
        x[i, : a.shape[0]] = a
    lengths = np.array([a.shape[0] for a in trajs])
    return TrajectoryDataset(x, lengths, Ts, {"source": str(path), "format": "mat"})
