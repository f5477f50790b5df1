"""`TrajectoryDataset`: M sampled trajectories of the backup closed loop, possibly of different lengths."""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from collections.abc import Callable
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
        Ts: sampling period of the recorded states (s).
        meta: free-form metadata (system, ts, omega_lo/hi, seed, source), JSON-serialisable.

    Raises:
        ValueError: x not (M, L, n) with M >= 1, lengths not (M,) in 2..L, non-finite valid samples, Ts not
            positive.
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
        """State dimension."""
        return self.x.shape[2]

    @property
    def n_trajectories(self) -> int:
        """Number of trajectories M."""
        return self.x.shape[0]

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Snapshot pairs (x_k, x_{k+1}) of every trajectory, (N, n) each (eq. 13)."""
        X, Xp = [], []
        for i, L in enumerate(self.lengths):
            X.append(self.x[i, : L - 1])
            Xp.append(self.x[i, 1:L])
        return np.concatenate(X), np.concatenate(Xp)

    def windows(
        self, K: int, absorbing: Callable[[np.ndarray], np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """All windows of K+1 consecutive samples: anchors with their true K-step future.

        Args:
            K: horizon.
            absorbing: optional callable (S, n) -> (S,) bool telling that a state is a fixed point of the
                backup loop (it stays there exactly); a trajectory ending in such a state is extended with
                copies of it, so short recorded logs still give anchors.

        Returns:
            (N, K+1, n) windows and (N, 2) int (trajectory, start index).

        Raises:
            ValueError: no trajectory has K + 1 samples.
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
                f"(data.n_samples >= {K + 1}) so every anchor's true future is known"
            )
        return np.stack(wins), np.asarray(idx, dtype=np.int64)

    def split(self, fraction: float, seed: int = 0) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Split by trajectory (no trajectory in both parts).

        Args:
            fraction: share of the trajectories in the first part (`split_size` rounds it).
            seed: seed of the permutation.

        Returns:
            (first, second) datasets, each keeping the recorded order of its trajectories (and its part of
            the per-trajectory meta["recorded_lengths"], when there is one).
        """
        rng = np.random.default_rng(seed)
        perm = rng.permutation(self.n_trajectories)
        k = self.split_size(self.n_trajectories, fraction)
        a, b = np.sort(perm[:k]), np.sort(perm[k:])

        def mk(ix: np.ndarray) -> TrajectoryDataset:
            meta = dict(self.meta)
            if "recorded_lengths" in meta:
                meta["recorded_lengths"] = [int(meta["recorded_lengths"][i]) for i in ix]
            return TrajectoryDataset(self.x[ix], self.lengths[ix], self.Ts, meta)

        return mk(a), mk(b)

    @staticmethod
    def split_size(n_trajectories: int, fraction: float) -> int:
        """The number of trajectories `split(fraction)` puts in its first part.

        Args:
            n_trajectories: trajectories in the dataset.
            fraction: share of them in the first part.

        Returns:
            round(fraction * n_trajectories).
        """
        return int(round(fraction * n_trajectories))

    def save(self, path: str | os.PathLike) -> Path:
        """Write a `.npz` atomically (temporary file + rename): an interrupted save leaves no partial file.

        Args:
            path: the file to write.

        Returns:
            The path written.
        """

        def write(fh):
            np.savez(
                fh,
                x=self.x,
                lengths=self.lengths,
                Ts=np.float64(self.Ts),
                meta=np.array(json.dumps(self.meta)),
            )

        return atomic_write(path, write)


def load_dataset(path: str | os.PathLike, Ts: float | None = None) -> TrajectoryDataset:
    """Load a `.npz` written by `TrajectoryDataset.save` or a `.mat` in the reference layout.

    Args:
        path: the file (`data.path`).
        Ts: the configured sampling period (`data.Ts`); None takes the file's. A file that records another
            period is refused.

    Returns:
        The dataset.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming `data.path` for an unknown suffix, a truncated or corrupted file or missing arrays,
            and `data.Ts` when the file's period contradicts `Ts`.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"data.path: no such file {str(path)!r}")
    if path.suffix == ".mat":
        from kcbf.data.mat_import import load_mat_trajectories

        return load_mat_trajectories(path, Ts=Ts)
    if path.suffix != ".npz":
        raise ValueError(f"data.path: expected a .npz or .mat file, got {path.suffix!r}")
    arrays = _read_npz(path)
    missing = {"x", "lengths", "Ts"} - set(arrays)
    if missing:
        raise ValueError(f"data.path: {path} lacks arrays {sorted(missing)}")
    file_Ts = float(arrays["Ts"])
    check_sampling_period(path, file_Ts, Ts)
    try:
        meta = json.loads(str(arrays["meta"])) if "meta" in arrays else {}
    except json.JSONDecodeError as exc:
        raise ValueError(f"data.path: {path} is corrupted (its meta is not JSON: {exc})") from exc
    return TrajectoryDataset(arrays["x"], arrays["lengths"], file_Ts, meta)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of the archive, read in full (so a damaged member fails here, with a message)."""
    try:
        if not zipfile.is_zipfile(path):
            raise zipfile.BadZipFile("not a zip archive")
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (
        zipfile.BadZipFile,
        EOFError,
        zlib.error,
        OSError,
        ValueError,
        KeyError,
        NotImplementedError,
        RuntimeError,
    ) as exc:  # what zipfile, zlib and numpy raise for damaged archives
        raise ValueError(
            f"data.path: cannot read {path}: the .npz file is truncated or corrupted "
            f"({type(exc).__name__}: {exc}); record or copy it again"
        ) from exc


def check_sampling_period(path: str | os.PathLike, file_Ts: float, Ts: float | None) -> None:
    """Refuse a configured `data.Ts` that contradicts the period recorded in a file.

    Args:
        path: the file (for the message).
        file_Ts: the period the file records (s).
        Ts: the configured period (s), or None (nothing to check).

    Raises:
        ValueError: the periods differ (relative tolerance 1e-9), naming `data.Ts`.
    """
    if Ts is not None and not math.isclose(float(Ts), file_Ts, rel_tol=1e-9, abs_tol=0.0):
        raise ValueError(
            f"data.Ts: {path} was recorded every {file_Ts:g} s but the config says data.Ts={float(Ts):g}; "
            f"set data.Ts={file_Ts:g}, or data.Ts=null to take the file's"
        )
