"""Closed-loop simulation of the true system under a (filtered) legacy controller."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm.auto import tqdm

if TYPE_CHECKING:
    from kcbf.safety.filter import RobustCBFFilter
    from kcbf.systems.base import ControlAffineSystem


@dataclass
class Rollout:
    """Result of one episode.

    Attributes:
        t: (T,) control instants (s).
        x: (T, N, n) true states at those instants.
        u: (T-1, N, m) applied inputs.
        u_nominal: (T-1, N, m) legacy inputs.
        x_fine: (T_fine, N, n) true states at every inner step (for barrier checks between samples).
        fallback: (T-1, N) bool, the filter applied the backup.
        solve_time: (T-1, N) QP solve times (s).
        step_time: (T-1, N) filter step times (s).
        predictions: (T-1, N, K+1, n) the predicted backups the filter used.
        bounds: (T-1, N, K+1) their error bounds.
        infos: per step, the `FilterInfo` (empty without filter).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_nominal: np.ndarray
    x_fine: np.ndarray
    fallback: np.ndarray
    solve_time: np.ndarray
    step_time: np.ndarray
    predictions: np.ndarray
    bounds: np.ndarray
    infos: list = field(default_factory=list)


def control_grid(duration: float, dt: float, ts: float) -> tuple[int, int]:
    """The control grid of an episode.

    Args:
        duration: episode length (s).
        dt: control period (s).
        ts: inner world step (s).

    Returns:
        (control periods in `duration`, inner world steps per period).

    Raises:
        ValueError: duration and dt not positive multiples of ts.
    """
    n_steps = int(round(duration / dt))
    n_inner = int(round(dt / ts))
    if n_steps < 1 or n_inner < 1 or abs(n_inner * ts - dt) > 1e-9:
        raise ValueError(f"scenario: duration {duration} and dt {dt} must be positive multiples of ts {ts}")
    return n_steps, n_inner


def run_episode(
    system: ControlAffineSystem,
    x0: np.ndarray,
    legacy: Callable[[float, np.ndarray], np.ndarray],
    filt: RobustCBFFilter | None = None,
    duration: float = 10.0,
    dt: float = 0.1,
    ts: float = 0.02,
    progress: bool = False,
    stop_when_done: bool = False,
) -> Rollout:
    """Simulate one agent: every `dt` the legacy input is filtered and held (ZOH), the world advances in
    inner steps `ts` with the exact system step.

    Args:
        system: the world system.
        x0: (n,) initial state.
        legacy: the legacy controller, (t, x) -> u0 (`kcbf.legacy`).
        filt: a `RobustCBFFilter`, or None (the legacy controller alone).
        duration: episode length (s).
        dt: control period (s).
        ts: inner world step (s); a fallback runs the backup recomputed at every inner step.
        progress: show a tqdm progress bar.
        stop_when_done: end once the legacy controller is done (phase 2) and the robot stopped.

    Returns:
        The rollout (N = 1).

    Raises:
        ValueError: x0 not n finite numbers, or a bad control grid.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (system.n,):
        raise ValueError(
            f"scenario.start: expected {system.n} numbers {list(system.state_names)}, got {x0.shape}"
        )
    if not np.all(np.isfinite(x0)):
        raise ValueError(f"scenario.start: contains NaN or inf: {x0.tolist()}")
    n_steps, n_inner = control_grid(duration, dt, ts)
    K = filt.ctrl.K if filt is not None else 0
    xs, us, u0s, fine = [x0], [], [], [x0]
    fb, solve, step, preds, bounds, infos = [], [], [], [], [], []
    x = x0
    step_np = getattr(system, "step_np", None)
    step_np = step_np if callable(step_np) else None
    for i in tqdm(range(n_steps), desc="closed loop", disable=not progress, unit="step"):
        t = i * dt
        u0 = np.asarray(legacy(t, x), dtype=np.float64)
        if filt is not None:
            u, info = filt(x, u0)
            fb.append(info.fallback)
            solve.append(info.solve_time)
            step.append(info.step_time)
            preds.append(filt.last_prediction)
            bounds.append(filt.last_bound)
            infos.append(info)
        else:
            u = u0
            fb.append(False)
            solve.append(np.nan)
            step.append(np.nan)
        backup_now = filt is not None and fb[-1]
        if step_np is not None and not backup_now:  # the system's numpy step (a capability), u held
            xn, un = x[None], np.asarray(u, dtype=np.float64)[None]
            for _ in range(n_inner):
                xn = step_np(xn, un, ts)
                fine.append(xn[0].copy())
            x = xn[0].copy()
        else:
            xt = torch.from_numpy(x)[None]
            ut = torch.from_numpy(u)[None]
            for _ in range(n_inner):
                if backup_now:
                    # a fallback runs the backup as the model learned it: recomputed every inner step, with
                    # its stop rule (holding pi(x) for a whole control period would leave the certified flow)
                    xt = filt.backup.snap(system.step(xt, filt.backup(xt), ts), ts)
                else:
                    xt = system.step(xt, ut, ts)
                fine.append(xt[0].numpy().copy())
            x = xt[0].numpy().copy()
        xs.append(x)
        us.append(u)
        u0s.append(u0)
        if stop_when_done and getattr(legacy, "phase", 0) == 2 and abs(x[2]) < 1e-6:
            break
    T = len(xs)
    n = system.n
    pred_arr = np.stack(preds)[:, None] if preds else np.zeros((T - 1, 1, K + 1, n))
    return Rollout(
        t=np.arange(T) * dt,
        x=np.stack(xs)[:, None],
        u=np.stack(us)[:, None],
        u_nominal=np.stack(u0s)[:, None],
        x_fine=np.stack(fine)[:, None],
        fallback=np.array(fb)[:, None],
        solve_time=np.array(solve)[:, None],
        step_time=np.array(step)[:, None],
        predictions=pred_arr,
        bounds=np.stack(bounds)[:, None] if bounds else np.zeros((T - 1, 1, K + 1)),
        infos=infos,
    )
