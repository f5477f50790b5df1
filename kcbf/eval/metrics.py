"""Episode metrics, always computed from the TRUE simulated states (never from predictions)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from kcbf.safety.barriers import CircleObstacle
from kcbf.sim.closed_loop import Rollout


def episode_metrics(roll: Rollout, obstacles: list[CircleObstacle], legacy=None, position=(0, 1)) -> dict:
    """Flat dict of scalars for one single-agent episode."""
    p = roll.x_fine[:, 0, list(position)]
    out: dict = {"n_steps": int(roll.u.shape[0]), "duration_s": float(roll.t[-1])}
    if obstacles:
        h = np.stack([o.h(p) for o in obstacles], axis=1)  # (T_fine, M)
        dist = np.stack([np.hypot(*(p - [o.cx, o.cy]).T) - o.r for o in obstacles], axis=1)
        out["min_true_barrier"] = float(h.min())
        out["min_obstacle_distance_m"] = float(dist.min())
        out["violation_samples"] = int((h < 0).any(axis=1).sum())
        out["collisions"] = int(_count_entries(h.min(axis=1) < 0))
    if legacy is not None:
        out["goal_reached"] = legacy.reached_goal_at is not None
        out["time_to_goal_s"] = float(legacy.reached_goal_at) if legacy.reached_goal_at is not None else float("nan")
        out["returned"] = legacy.returned_at is not None
        out["time_to_return_s"] = float(legacy.returned_at) if legacy.returned_at is not None else float("nan")
    du = np.linalg.norm(roll.u[:, 0] - roll.u_nominal[:, 0], axis=1)
    out["mean_intervention"] = float(du.mean())
    out["max_intervention"] = float(du.max())
    out["fallback_steps"] = int(roll.fallback.sum())
    reasons = Counter(i.reason for i in roll.infos if i is not None and i.fallback)
    out["fallback_reasons"] = dict(reasons)
    st = roll.solve_time[np.isfinite(roll.solve_time)]
    tt = roll.step_time[np.isfinite(roll.step_time)]
    if st.size:
        out["qp_solve_ms_median"] = float(np.median(st) * 1e3)
        out["qp_solve_ms_p99"] = float(np.percentile(st, 99) * 1e3)
    if tt.size:
        out["filter_step_ms_median"] = float(np.median(tt) * 1e3)
        out["filter_step_ms_p99"] = float(np.percentile(tt, 99) * 1e3)
    b = roll.bounds[:, 0, -1]
    b = b[np.isfinite(b)]
    if b.size:
        out["bound_K_median_m"] = float(np.median(b))
        out["bound_K_max_m"] = float(b.max())
    return out


def _count_entries(mask: np.ndarray) -> int:
    """Number of separate entries into the unsafe set (rising edges of a boolean series)."""
    m = mask.astype(int)
    return int(((m[1:] - m[:-1]) == 1).sum() + m[0])
