"""Import recorded trajectories stored in the authors' MATLAB layout: a cell array `X_train` of (L_i, n)
matrices (rows = samples every Ts), optionally `T_train` with the sample times."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.io

from kcbf.data.dataset import TrajectoryDataset, check_sampling_period


def load_mat_trajectories(
    path: str | os.PathLike, Ts: float | None = None, n: int | None = None, key: str = "X_train"
) -> TrajectoryDataset:
    """Read a cell array of trajectories from a MATLAB file into a `TrajectoryDataset`.

    Args:
        path: the `.mat` file.
        Ts: sampling period; inferred from `T_train` when omitted, checked against it when both are there.
        n: expected state dimension (checked when given).
        key: the variable holding the trajectories, a cell (1, M) of (L_i, n) matrices.

    Returns:
        The dataset, NaN-padded to the longest trajectory.

    Raises:
        ValueError: naming the index of a ragged-width, non-finite or too short trajectory; `data.path` for a
            file scipy cannot read (truncated or corrupted); `data.Ts` when `Ts` contradicts `T_train`.
    """
    path = Path(path)
    try:
        raw = scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises several types for corrupt files
        raise ValueError(
            f"data.path: cannot read MATLAB file {path}: it is truncated or corrupted "
            f"({type(exc).__name__}: {exc}); record or copy it again"
        ) from exc
    if key not in raw:
        raise ValueError(
            f"data.path: {path} has no variable {key!r} (found {sorted(k for k in raw if k[0] != '_')})"
        )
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
    if "T_train" in raw:
        t = np.asarray(np.asarray(raw["T_train"]).ravel()[0], dtype=np.float64).ravel()
        file_Ts = float(np.round(np.median(np.diff(t)), 12))
        check_sampling_period(path, file_Ts, Ts)
        Ts = file_Ts if Ts is None else Ts
    elif Ts is None:
        raise ValueError(f"data.Ts: {path} has no T_train to take the sampling period from; set data.Ts")
    L = max(a.shape[0] for a in trajs)
    x = np.full((len(trajs), L, n), np.nan)
    for i, a in enumerate(trajs):
        x[i, : a.shape[0]] = a
    lengths = np.array([a.shape[0] for a in trajs])
    return TrajectoryDataset(x, lengths, Ts, {"source": str(path), "format": "mat"})
