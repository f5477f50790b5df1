"""Collect backup-policy trajectories from initial states drawn uniformly in a box Omega."""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from kcbf.backup.base import BackupPolicy, rollout, sampled_flow_np
from kcbf.data.dataset import TrajectoryDataset
from kcbf.systems.base import ControlAffineSystem


def sample_box(lo: ArrayLike, hi: ArrayLike, count: int, generator: torch.Generator) -> torch.Tensor:
    """Uniform samples in the box [lo, hi].

    Args:
        lo: (n,) lower corner.
        hi: (n,) upper corner, >= lo.
        count: number of samples.
        generator: the torch generator drawn from (seeded by the caller).

    Returns:
        (count, n) float64 samples.

    Raises:
        ValueError: non-finite bounds, lo and hi of different lengths, hi < lo (naming `data.omega`).
    """
    lo = torch.as_tensor(lo, dtype=torch.float64)
    hi = torch.as_tensor(hi, dtype=torch.float64)
    if not (bool(torch.isfinite(lo).all()) and bool(torch.isfinite(hi).all())):
        raise ValueError("data.omega: bounds must be finite")
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(
            f"data.omega: lo and hi must be equal-length vectors, got {tuple(lo.shape)} and {tuple(hi.shape)}"
        )
    if bool((hi < lo).any()):
        raise ValueError(f"data.omega: hi < lo in coordinates {(hi < lo).nonzero().ravel().tolist()}")
    return lo + (hi - lo) * torch.rand(count, lo.numel(), generator=generator, dtype=torch.float64)


def collect_backup_data(
    system: ControlAffineSystem,
    policy: BackupPolicy,
    omega_lo: ArrayLike,
    omega_hi: ArrayLike,
    n_trajectories: int,
    n_samples: int,
    Ts: float,
    ts: float,
    seed: int = 0,
    batch_size: int = 256,
    progress: bool = True,
) -> TrajectoryDataset:
    """Simulate backup trajectories from initial states drawn uniformly in the box Omega = [lo, hi].

    When the policy's `terminate` fires at a sample (after the first), the trajectory ends there (that
    sample included; NaN padding after it, `lengths` and meta["terminated"] record it). Nothing is written
    to disk: save with `TrajectoryDataset.save`, which is atomic.

    Args:
        system: the (world) system.
        policy: the backup policy whose closed loop is recorded (`kcbf.backup.base.rollout`).
        omega_lo: (n,) lower corner of Omega.
        omega_hi: (n,) upper corner of Omega.
        n_trajectories: number of trajectories M.
        n_samples: samples per trajectory, the initial state included (>= 2).
        Ts: sample period (s).
        ts: inner (hold) step (s); Ts must be a multiple of it.
        seed: seed of the initial states.
        batch_size: trajectories simulated together.
        progress: show a tqdm progress bar.

    Returns:
        The dataset, (M, n_samples, n), its metadata recording system, backup, Ts, ts, Omega, seed.

    Raises:
        ValueError: n_trajectories < 1, n_samples < 2, Omega of the wrong length or invalid.
    """
    if n_trajectories < 1:
        raise ValueError(f"data.n_trajectories: must be >= 1, got {n_trajectories}")
    if n_samples < 2:
        raise ValueError(f"data.n_samples: must be >= 2, got {n_samples}")
    if len(omega_lo) != system.n:
        raise ValueError(
            f"data.omega: expected {system.n} bounds for system {system.name}, got {len(omega_lo)}"
        )
    gen = torch.Generator().manual_seed(int(seed))
    x0 = sample_box(omega_lo, omega_hi, n_trajectories, gen)
    chunks = []
    with torch.no_grad():
        for start in tqdm(
            range(0, n_trajectories, batch_size),
            desc="collect backup data",
            disable=not progress,
            unit="batch",
        ):
            chunks.append(rollout(system, policy, x0[start : start + batch_size], ts, Ts, n_samples))
    x = torch.cat(chunks)
    lengths = np.full(n_trajectories, n_samples)
    meta = {
        "system": system.name,
        "system_config": system.config(),
        "backup": policy.name,
        "Ts": Ts,
        "ts": ts,
        "omega_lo": [float(v) for v in omega_lo],
        "omega_hi": [float(v) for v in omega_hi],
        "seed": int(seed),
        "source": "simulated",
    }
    stop = policy.terminate(x.reshape(-1, system.n))
    if stop is not None:  # early end (e.g. ground contact): keep samples up to and including the first stop
        stop = stop.reshape(n_trajectories, n_samples).clone()
        stop[:, 0] = False  # the check starts after the first step, so every trajectory has >= 2 samples
        hit = stop.any(dim=1)
        lengths = np.where(hit.numpy(), stop.to(torch.int64).argmax(dim=1).numpy() + 1, n_samples)
        x[torch.arange(n_samples)[None, :] >= torch.from_numpy(lengths)[:, None]] = float("nan")
        meta["terminated"] = int(hit.sum())
    return TrajectoryDataset(x.numpy(), lengths, Ts, meta)


def extend_with_backup(
    data: TrajectoryDataset,
    system: ControlAffineSystem,
    policy: BackupPolicy,
    ts: float,
    n_samples: int,
) -> TrajectoryDataset:
    """Continue the recorded trajectories shorter than `n_samples` by the simulated backup flow from their
    last recorded state, so that every start of a log cut early (e.g. the authors' quadrotor data, cut once
    ||(v, omega)|| < 0.05) has a K-step future for the bound, the margins and the held-out coverage.

    The continuation is the model's (`kcbf.backup.base.sampled_flow_np`: numpy where the closed loop offers
    it), not a measurement: meta["recorded_lengths"] keeps how much of each trajectory was recorded, so that
    accuracy on recorded samples only can still be scored (`kcbf.eval.metrics.recorded_position_error`). A
    continuation ends where the policy's `terminate` fires (that sample kept), as in `collect_backup_data`.

    Args:
        data: the recorded trajectories, (M, L, n).
        system: the (world) system.
        policy: the backup policy the data were recorded under.
        ts: inner (hold) step (s); data.Ts must be a multiple of it.
        n_samples: samples every trajectory should have (e.g. horizon + 1).

    Returns:
        The dataset, (M, max(L, n_samples), n); `data` itself when no trajectory is shorter.
    """
    short = np.flatnonzero(data.lengths < int(n_samples))
    if short.size == 0:
        return data
    M, L, n = data.x.shape
    Lout = max(L, int(n_samples))
    x = np.full((M, Lout, n), np.nan)
    x[:, :L] = data.x
    lengths = data.lengths.copy()
    last = data.x[short, data.lengths[short] - 1]
    extra = int(n_samples) - int(data.lengths[short].min()) + 1
    # (S, extra, n), cont[:, 0] = last: numpy where the closed loop offers it (the quadrotor), else torch
    cont = sampled_flow_np(system, policy, last, ts, data.Ts, extra)
    with torch.no_grad():
        stop = policy.terminate(torch.from_numpy(cont.reshape(-1, n)))
    stop = np.zeros(cont.shape[:2], bool) if stop is None else stop.numpy().reshape(cont.shape[:2])
    stop[:, 0] = False
    for row, i in enumerate(short):
        need = int(n_samples) - int(data.lengths[i])  # samples to add
        hit = np.flatnonzero(stop[row, 1 : need + 1])
        add = need if hit.size == 0 else int(hit[0]) + 1
        x[i, data.lengths[i] : data.lengths[i] + add] = cont[row, 1 : add + 1]
        lengths[i] = data.lengths[i] + add
    meta = {
        **data.meta,
        "recorded_lengths": [int(v) for v in data.meta.get("recorded_lengths", data.lengths)],
        "extended": {"trajectories": int(short.size), "to_samples": int(n_samples), "by": policy.name},
    }
    return TrajectoryDataset(x, lengths, data.Ts, meta)
