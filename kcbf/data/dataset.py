"""`TrajectoryDataset`: M sampled trajectories of the backup closed loop, possibly of different lengths."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kcbf._io import atomic_write


@dataclass
class TrajectoryDataset:
    """Trajectories sampled every `Ts`.

    Attributes:
        x: (M, L, n) float64 states; rows past a trajectory's length are NaN.
        lengths: (M,) int number of valid samples per trajectory.
        Ts: sampling period of the recorded states.
        meta: free-form metadata (system, ts, omega_lo/hi, seed, source), JSON-serialisable.
    """

    x: np.ndarray
    lengths: np.ndarray
    Ts: float
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.x = np.asarray(self.x, dtype=np.float64)
        self.lengths = np.asarray(self.lengths, dtype=np.int64)
        if self.x.ndim != 3:
            raise ValueError(f"x: expected (M, L, n) trajectories, got shape {self.x.shape}")
        M, L, _ = self.x.shape
        if self.lengths.shape != (M,):
            raise ValueError(f"lengths: expected shape ({M},), got {self.lengths.shape}")
        if M == 0:
            raise ValueError("x: dataset holds no trajectory")
        if (self.lengths < 2).any() or (self.lengths > L).any():
            i = int(np.flatnonzero((self.lengths < 2) | (self.lengths > L))[0])
            raise ValueError(f"lengths: trajectory {i} has {self.lengths[i]} samples (need 2..{L})")
        for i in range(M):
            if not np.all(np.isfinite(self.x[i, : self.lengths[i]])):
                raise ValueError(f"x: trajectory {i} contains NaN or inf")
        if not (np.isfinite(self.Ts) and self.Ts > 0):
            raise ValueError(f"Ts: must be positive, got {self.Ts}")

    @property
    def n(self) -> int:
        return self.x.shape[2]

    @property
    def n_trajectories(self) -> int:
        return self.x.shape[0]

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Snapshot pairs (x_k, x_{k+1}) of every trajectory, (N, n) each (eq. 13)."""
        X, Xp = [], []
        for i, L in enumerate(self.lengths):
            X.append(self.x[i, : L - 1])
            Xp.append(self.x[i, 1:L])
        return np.concatenate(X), np.concatenate(Xp)

    def windows(self, K: int, absorbing=None) -> tuple[np.ndarray, np.ndarray]:
        """All windows of K+1 consecutive samples: anchors with their true K-step future.

        Args:
            K: horizon.
            absorbing: optional callable (S, n) -> (S,) bool telling that a state is a fixed point of the
                backup loop (it stays there exactly); a trajectory ending in such a state is extended with
                copies of it, so short recorded logs still give anchors.

        Returns:
            (N, K+1, n) windows and (N, 2) int (trajectory, start index).
        """
        wins, idx = [], []
        for i, L in enumerate(self.lengths):
            tr = self.x[i, :L]
            if absorbing is not None and bool(absorbing(tr[-1:])[0]):
                tr = np.concatenate([tr, np.repeat(tr[-1:], K, axis=0)])
            for j in range(min(L, tr.shape[0] - K)):
                wins.append(tr[j : j + K + 1])
                idx.append((i, j))
        if not wins:
            raise ValueError(
                f"data: no trajectory has {K + 1} samples (K = {K}); record longer trajectories "
                f"(data.n_samples >= {K + 1}) so every anchor's true future is known")
        return np.stack(wins), np.asarray(idx, dtype=np.int64)

    def split(self, fraction: float, seed: int = 0) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Split by trajectory into (first, second) with `fraction` of the trajectories in the first."""
        rng = np.random.default_rng(seed)
        perm = rng.permutation(self.n_trajectories)
        k = int(round(fraction * self.n_trajectories))
        a, b = np.sort(perm[:k]), np.sort(perm[k:])
        mk = lambda ix: TrajectoryDataset(self.x[ix], self.lengths[ix], self.Ts, dict(self.meta))  # noqa: E731
        return mk(a), mk(b)

    def save(self, path: str | os.PathLike) -> Path:
        """Write `.npz` atomically (temporary file + rename): an interrupted save leaves no partial file."""
        def write(fh):
            np.savez(fh, x=self.x, lengths=self.lengths, Ts=np.float64(self.Ts), meta=np.array(json.dumps(self.meta)))

        return atomic_write(path, write)


def load_dataset(path: str | os.PathLike, Ts: float | None = None) -> TrajectoryDataset:
    """Load a `.npz` written by `TrajectoryDataset.save` or a `.mat` in the reference layout."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"data.path: no such file {str(path)!r}")
    if path.suffix == ".mat":
        from kcbf.data.mat_import import load_mat_trajectories

        return load_mat_trajectories(path, Ts=Ts)
    if path.suffix != ".npz":
        raise ValueError(f"data.path: expected a .npz or .mat file, got {path.suffix!r}")
    with np.load(path, allow_pickle=False) as z:
        missing = {"x", "lengths", "Ts"} - set(z.files)
        if missing:
            raise ValueError(f"data.path: {path} lacks arrays {sorted(missing)}")
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        return TrajectoryDataset(z["x"], z["lengths"], float(z["Ts"]), meta)
