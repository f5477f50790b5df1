"""Backup data where landing quadrotors actually go (on-policy starts), for the landing experiment.

A box of independent state coordinates wastes most samples on states no lander visits (rotor speeds, tilts
and velocities are strongly correlated in a descent), and a Koopman model fitted on such a box predicts the
visited states poorly. Here the starts of the recorded backup trajectories are drawn from simulated descents:

1. `n_runs` quadrotors start hovering at random positions and descend under a *blend* of the legacy PD
   lander (target vertical speed drawn from `descent_speed`) and the backup, u = lam u_legacy + (1 - lam)
   pi(x) with lam drawn per run from `blend` (a supervisory filter produces such blends), for at most
   `run_time` seconds or until z < `floor`; states are recorded every `record_every` seconds.
2. `n_trajectories` of the recorded states are drawn (a share `near_ground_share` of them with z below
   `near_ground_z`, where the ground effect acts) and perturbed by `jitter` (relative to the box widths);
3. from each, the backup is simulated for `n_samples` samples (sampling Ts, inner step ts), ending at
   the policy's `terminate` (ground contact), as `collect_backup_data` does.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tqdm.auto import tqdm

from kcbf.backup.base import rollout_np
from kcbf.backup.quadrotor import attitude_pd_voltages, yaw_frame
from kcbf.data.dataset import TrajectoryDataset


def simulate_descents(
    system,
    backup,
    n_runs: int,
    rng: np.random.Generator,
    xy: float = 0.3,
    z_range=(0.15, 2.2),
    descent_speed=(0.1, 2.5),
    blend=(0.0, 1.0),
    run_time: float = 3.0,
    dt: float = 0.01,
    record_every: float = 0.05,
    floor: float = 0.045,
    input_noise: float = 0.0,
    noise_hold: float = 0.03,
    progress: bool = False,
) -> np.ndarray:
    """Recorded states (S, 16) of blended legacy/backup descents (module docstring, step 1).

    input_noise: per run an amplitude a ~ U[0, input_noise] (V); every `noise_hold` seconds each rotor's
    voltage gets a fresh offset ~ U[-a, a] (clipped to the voltage bounds). A safety filter changes the
    lander's voltages, up to the bounds; without such perturbations its closed loop leaves the data (rotor
    speeds and body rates never seen), where the model and its calibrated margins do not hold."""
    if not (math.isfinite(input_noise) and input_noise >= 0 and noise_hold > 0):
        raise ValueError(
            f"data.descent: need input_noise >= 0 and noise_hold > 0, got {input_noise}, {noise_hold}"
        )
    from kcbf.systems.quadrotor_np import world_step_drawn_np

    B = int(n_runs)
    X = np.zeros((B, 16))
    X[:, 0:2] = rng.uniform(-xy, xy, (B, 2))
    X[:, 2] = rng.uniform(*z_range, B)
    X[:, 12:16] = system.hover_speed
    vd = -rng.uniform(*descent_speed, B)
    lam = rng.uniform(*blend, B)[:, None]
    kp = torch.tensor([1.0, 1.0, 0.7], dtype=torch.float64)
    kv = torch.tensor([0.5, 0.5, 2.0], dtype=torch.float64)
    v_target = torch.zeros(B, 3, dtype=torch.float64)
    v_target[:, 2] = torch.from_numpy(vd)
    lam_t = torch.from_numpy(lam)
    x = torch.from_numpy(X)
    alive = torch.ones(B, dtype=torch.bool)
    out = []
    every = max(1, int(round(record_every / dt)))
    steps = int(round(run_time / dt))
    amp = rng.uniform(0.0, input_noise, (B, 1)) if input_noise > 0 else np.zeros((B, 1))
    hold = max(1, int(round(noise_hold / dt)))
    u_lo, u_hi = system.u_min.numpy(), system.u_max.numpy()
    offset = np.zeros((B, 4))
    with torch.no_grad():
        for s in tqdm(range(steps), desc="landing descents", disable=not progress, leave=False):
            e = kp * yaw_frame(x, -x[:, 0:3]) + kv * yaw_frame(x, v_target - x[:, 6:9])
            u_leg = attitude_pd_voltages(system, x, e, backup.hover_voltage)
            u = lam_t * u_leg + (1 - lam_t) * backup(x)
            if input_noise > 0:
                if s % hold == 0:
                    offset = amp * rng.uniform(-1.0, 1.0, (B, 4))
                u = torch.from_numpy(np.clip(u.numpy() + offset, u_lo, u_hi))
            x = torch.where(
                alive[:, None], torch.from_numpy(world_step_drawn_np(system, x.numpy(), u.numpy(), dt)), x
            )
            alive &= x[:, 2] >= floor
            if s % every == 0:
                out.append(x[alive].numpy().copy())
            if not bool(alive.any()):
                break
    return np.concatenate(out)


def collect_landing_data(
    system,
    backup,
    n_trajectories: int,
    n_samples: int,
    Ts: float,
    ts: float,
    seed: int = 0,
    n_runs: int = 400,
    near_ground_share: float = 0.5,
    near_ground_z: float = 0.25,
    jitter: float = 0.02,
    progress: bool = True,
    descent: dict | None = None,
) -> TrajectoryDataset:
    """On-policy backup data (module docstring); `descent` holds the keyword arguments of `simulate_descents`
    (xy, z_range, descent_speed, blend, run_time, record_every, floor, input_noise, noise_hold)."""
    if n_trajectories < 2:
        raise ValueError(f"data.n_trajectories: must be >= 2, got {n_trajectories}")
    rng = np.random.default_rng(seed)
    pool = simulate_descents(system, backup, n_runs, rng, progress=progress, **(descent or {}))
    low = np.flatnonzero(pool[:, 2] < near_ground_z)
    high = np.flatnonzero(pool[:, 2] >= near_ground_z)
    n_low = min(low.size, int(round(near_ground_share * n_trajectories)))
    pick = np.concatenate(
        [
            rng.choice(low, n_low, replace=low.size < n_low) if n_low else np.zeros(0, int),
            rng.choice(high, n_trajectories - n_low, replace=high.size < n_trajectories - n_low),
        ]
    )
    x0 = pool[pick]
    width = pool.max(axis=0) - pool.min(axis=0)
    x0 = x0 + jitter * width * rng.uniform(-1, 1, x0.shape)
    x0[:, 2] = np.maximum(x0[:, 2], descent.get("floor", 0.045) - 0.003)
    chunks = []
    for s in tqdm(
        range(0, n_trajectories, 512), desc="collect backup data", disable=not progress, unit="batch"
    ):
        chunks.append(rollout_np(system, backup, x0[s : s + 512], ts, Ts, n_samples))
    x = torch.from_numpy(np.concatenate(chunks))
    lengths = np.full(n_trajectories, n_samples)
    stop = backup.terminate(x.reshape(-1, system.n))
    meta = {
        "system": system.name,
        "system_config": system.config(),
        "backup": backup.name,
        "Ts": Ts,
        "ts": ts,
        "seed": int(seed),
        "source": "simulated, on-policy starts (kcbf.data.landing)",
        "n_runs": int(n_runs),
        "near_ground_share": near_ground_share,
        "jitter": jitter,
    }
    if stop is not None:
        stop = stop.reshape(n_trajectories, n_samples).clone()
        stop[:, 0] = False
        hit = stop.any(dim=1)
        lengths = np.where(hit.numpy(), stop.to(torch.int64).argmax(dim=1).numpy() + 1, n_samples)
        x[torch.arange(n_samples)[None, :] >= torch.from_numpy(lengths)[:, None]] = float("nan")
        meta["terminated"] = int(hit.sum())
    return TrajectoryDataset(x.numpy(), lengths, Ts, meta)
