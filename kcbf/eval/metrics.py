"""Episode metrics, always computed from the TRUE simulated states (never from predictions).

Missing values: a time of an event that did not happen (goal not reached, not back, not all tasks done, no
deadlock) is NaN in the returned dict and ``null`` in the JSON files of a run (`kcbf._io.write_json` writes
every non-finite number as null): null means "did not happen / not measured", never a number.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from kcbf.safety.barriers import CircleObstacle
from kcbf.sim.closed_loop import Rollout

if TYPE_CHECKING:
    from kcbf.sim.multi_agent import SwarmRollout


def episode_metrics(
    roll: Rollout,
    obstacles: list[CircleObstacle],
    goal: ArrayLike | None = None,
    start: ArrayLike | None = None,
    tol: float = 0.05,
    return_to_start: bool = False,
    position: Sequence[int] = (0, 1),
) -> dict:
    """Flat metrics of one single-agent episode, from the true states at every inner step.

    Args:
        roll: the episode (`kcbf.sim.closed_loop.run_episode`).
        obstacles: the obstacles: minimum true barrier, minimum distance, violation samples.
        goal: (2,) goal position, or None: whether and when the position came closer than `tol` to it at a
            control instant (``time_to_goal_s`` is NaN when it never did: null in metrics.json).
        start: (2,) start position, for the way back.
        tol: the reach tolerance (m).
        return_to_start: also report the return to `start` after the goal.
        position: the position coordinates of the state.

    Returns:
        {name: scalar}: steps, duration, barrier and distance minima, violations, goal and return times,
        fallbacks, the steps of each certificate kind (``certificate_steps_<kind>``), filter timings.
    """
    p = roll.x_fine[:, 0, list(position)]
    out: dict = {"n_steps": int(roll.u.shape[0]), "duration_s": float(roll.t[-1])}
    if obstacles:
        h = np.stack([o.h(p) for o in obstacles], axis=1)  # (T_fine, M)
        dist = np.stack([np.hypot(*(p - [o.cx, o.cy]).T) - o.r for o in obstacles], axis=1)
        out["min_true_barrier"] = float(h.min())
        out["min_obstacle_distance_m"] = float(dist.min())
        out["violation_samples"] = int((h < 0).any(axis=1).sum())
        out["collisions"] = int(_count_entries(h.min(axis=1) < 0))
    if goal is not None:
        pc = roll.x[:-1, 0, list(position)]  # the states the legacy controller saw, one per control step
        reached = _first_within(pc, goal, tol)
        out["goal_reached"] = reached is not None
        out["time_to_goal_s"] = float(roll.t[reached]) if reached is not None else float("nan")
        if return_to_start and start is not None:
            back = None if reached is None else _first_within(pc[reached + 1 :], start, tol)
            back = None if back is None else reached + 1 + back
            out["returned"] = back is not None
            out["time_to_return_s"] = float(roll.t[back]) if back is not None else float("nan")
    du = np.linalg.norm(roll.u[:, 0] - roll.u_nominal[:, 0], axis=1)
    out["mean_intervention"] = float(du.mean())
    out["max_intervention"] = float(du.max())
    out["fallback_steps"] = int(roll.fallback.sum())
    reasons = Counter(i.reason for i in roll.infos if i is not None and i.fallback)
    out["fallback_reasons"] = dict(reasons)
    kinds = Counter(i.certificate for i in roll.infos if i is not None)  # the filter's kind per step
    out.update({f"certificate_steps_{k}": int(v) for k, v in sorted(kinds.items())})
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


def _first_within(p: np.ndarray, target, tol: float) -> int | None:
    """Index of the first position of p (T, 2) closer than tol to target (2,), or None."""
    d = np.hypot(*(p - np.asarray(target, dtype=np.float64)[:2]).T)
    hit = np.flatnonzero(d < tol)
    return int(hit[0]) if hit.size else None


def _count_entries(mask: np.ndarray) -> int:
    """Number of separate entries into the unsafe set (rising edges of a boolean series)."""
    m = mask.astype(int)
    return int(((m[1:] - m[:-1]) == 1).sum() + m[0])


def pairwise_distances(p: np.ndarray) -> np.ndarray:
    """Centre-to-centre distances of all pairs.

    Args:
        p: (T, N, 2) positions.

    Returns:
        (T, N, N) distances, +inf on the diagonal.
    """
    D = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    idx = np.arange(p.shape[1])
    D[:, idx, idx] = np.inf
    return D


def swarm_metrics(
    roll: SwarmRollout,
    obstacles: list[CircleObstacle],
    legacies: Sequence | None = None,
    d_min: float = 0.16,
    position: Sequence[int] = (0, 1),
) -> dict:
    """Flat metrics of one multi-agent episode, from the TRUE states at every inner step.

    Collisions: robot-robot when ||p_i - p_j|| < d_min, robot-obstacle when the obstacle barrier is < 0;
    counted as entries into the unsafe set, per pair. Tasks: a robot completed its task when it reached its
    goal and came back. Timing: `control_step_ms_*` is the filter's wall time for ALL agents together
    (prediction + assembly + N QPs) per control step; `per_agent_ms_median` is that divided by N.

    Missing times are NaN (null in metrics.json and episodes.jsonl): `time_to_complete_s` unless every robot
    completed its task, `mean_time_to_goal_s` when no robot reached its goal, `deadlock_at_s` without a
    deadlock.

    Args:
        roll: the episode (`kcbf.sim.multi_agent.run_swarm_episode`).
        obstacles: the obstacles every robot avoids.
        legacies: the robots' legacy controllers (their goal and return times), or None.
        d_min: robot-robot distance to keep (centre to centre, m).
        position: the position coordinates of the state.

    Returns:
        {name: scalar}: collisions, distance minima, tasks completed, times, deadlock, intervention,
        fallbacks, control-step timings.
    """
    p = roll.x_fine[:, :, list(position)]  # (T_fine, N, 2)
    N = p.shape[1]
    out: dict = {
        "n_agents": int(N),
        "n_steps": int(roll.u.shape[0]),
        "duration_s": float(roll.t[-1]),
        "stopped": getattr(roll, "stopped", ""),
    }
    collisions = 0
    if N > 1:
        D = pairwise_distances(p)
        iu = np.triu_indices(N, 1)
        Dp = D[:, iu[0], iu[1]]  # (T_fine, pairs)
        out["min_pairwise_distance_m"] = float(Dp.min())
        out["min_pairwise_barrier"] = float((Dp**2 - d_min**2).min())
        rr = int(sum(_count_entries(Dp[:, k] < d_min) for k in range(Dp.shape[1])))
        out["collisions_robot_robot"] = rr
        out["pair_violation_samples"] = int((Dp < d_min).any(axis=1).sum())
        collisions += rr
    if obstacles:
        h = np.stack([o.h(p) for o in obstacles], axis=2)  # (T_fine, N, M)
        dist = np.stack([np.linalg.norm(p - [o.cx, o.cy], axis=-1) - o.r for o in obstacles], axis=2)
        ro = int(sum(_count_entries(h[:, i, j] < 0) for i in range(N) for j in range(len(obstacles))))
        out["min_obstacle_distance_m"] = float(dist.min())
        out["min_obstacle_barrier"] = float(h.min())
        out["collisions_robot_obstacle"] = ro
        collisions += ro
    out["collisions"] = collisions
    if legacies is not None:
        reached = np.array([lg.reached_goal_at is not None for lg in legacies])
        returned = np.array([lg.returned_at is not None for lg in legacies])
        done = reached & returned
        out["tasks_completed"] = int(done.sum())
        out["completion_rate"] = float(done.mean())
        out["all_completed"] = bool(done.all())
        out["time_to_complete_s"] = (
            float(max(lg.returned_at for lg in legacies)) if done.all() else float("nan")
        )
        goal_t = [lg.reached_goal_at for lg in legacies if lg.reached_goal_at is not None]
        out["mean_time_to_goal_s"] = float(np.mean(goal_t)) if goal_t else float("nan")
        out["detours"] = int(sum(getattr(lg, "detours", 0) for lg in legacies))
    deadlock_at = getattr(roll, "deadlock_at", None)
    out["deadlock"] = deadlock_at is not None
    out["deadlock_at_s"] = float(deadlock_at) if deadlock_at is not None else float("nan")
    stalled = getattr(roll, "stalled", None)
    out["deadlocked_robots"] = [int(i) for i in np.flatnonzero(stalled)] if stalled is not None else []
    du = np.linalg.norm(roll.u - roll.u_nominal, axis=-1)  # (T-1, N)
    out["mean_intervention"] = float(du.mean()) if du.size else 0.0
    out["max_intervention"] = float(du.max()) if du.size else 0.0
    out["fallback_steps"] = int(roll.fallback.sum())
    kinds = Counter(i.certificate for step in roll.infos for i in step if i is not None)  # agent-steps
    out.update({f"certificate_steps_{k}": int(v) for k, v in sorted(kinds.items())})
    # grouped by kind: "no certified input (slack 0.3 > 1e-06)" -> "no certified input"
    reasons = Counter(
        i.reason.split(" (")[0] for step in roll.infos for i in step if i is not None and i.fallback
    )
    out["fallback_reasons"] = dict(reasons)
    ct = getattr(roll, "control_step_time", None)
    if ct is not None and np.isfinite(ct).any():
        ct = ct[np.isfinite(ct)]
        out["control_step_ms_median"] = float(np.median(ct) * 1e3)
        out["control_step_ms_p99"] = float(np.percentile(ct, 99) * 1e3)
        out["control_step_ms_max"] = float(ct.max() * 1e3)
        out["per_agent_ms_median"] = float(np.median(ct) * 1e3 / N)
    pt = getattr(roll, "predict_time", None)
    if pt is not None and np.isfinite(pt).any():
        out["batched_predict_ms_median"] = float(np.median(pt[np.isfinite(pt)]) * 1e3)
    st = roll.solve_time[np.isfinite(roll.solve_time)]
    if st.size:
        out["qp_solve_ms_median"] = float(np.median(st) * 1e3)
    nb = getattr(roll, "neighbours", None)
    if nb is not None and nb.size:
        out["neighbours_mean"] = float(nb.mean())
        out["neighbours_max"] = int(nb.max())
    b = roll.bounds[..., -1] if roll.bounds.size else np.zeros(0)
    b = b[np.isfinite(b)]
    if b.size:
        out["bound_K_median_m"] = float(np.median(b))
        out["bound_K_max_m"] = float(b.max())
    return out


def recorded_prediction_error(
    predict: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    recorded: ArrayLike,
    K: int,
    components: Sequence[int],
    starts: str = "all",
    chunk: int = 2048,
) -> dict:
    """Pooled k-step prediction error on recorded samples only (never on a simulated continuation).

    From each start j of trajectory i (every recorded sample but the last, or only j = 0), the prediction
    x_hat_{j+k}, k = 1..K, is compared with the recorded x_{j+k} wherever j + k < recorded[i]; the errors
    ||x_hat - x|| on `components` (e.g. the position) of all such (i, j, k) are pooled.

    Args:
        predict: (B, n) -> (B, K+1, n) predicted trajectories (index 0 the start).
        x: (M, L, n) trajectories (NaN or anything past the recorded part).
        recorded: (M,) recorded samples per trajectory.
        K: horizon.
        components: state coordinates compared.
        starts: "all" (every recorded start) or "first" (j = 0 only).
        chunk: starts predicted per call.

    Returns:
        {"mean": pooled mean, "max": pooled max, "count": errors pooled, "per_k_mean": (K,) mean error per k
        (NaN where no sample)}.
    """
    rec = np.asarray(recorded, dtype=np.int64)
    comps = list(components)
    rows = [(i, j) for i in range(x.shape[0]) for j in (range(rec[i] - 1) if starts == "all" else [0])]
    total, count, worst = np.zeros(K), np.zeros(K), 0.0
    for s in range(0, len(rows), chunk):
        ij = np.asarray(rows[s : s + chunk])
        pred = np.asarray(predict(x[ij[:, 0], ij[:, 1]].copy()))[:, 1 : K + 1][..., comps]  # (B, K, c)
        t = ij[:, 1:2] + np.arange(1, K + 1)[None]  # (B, K) target sample index
        ok = t < rec[ij[:, 0]][:, None]
        truth = x[ij[:, 0][:, None], np.minimum(t, x.shape[1] - 1)][..., comps]
        err = np.where(ok, np.linalg.norm(pred - truth, axis=-1), 0.0)
        total += err.sum(0)
        count += ok.sum(0)
        worst = max(worst, float(err.max()))
    n = float(count.sum())
    return {
        "mean": float(total.sum() / n) if n else float("nan"),
        "max": worst if n else float("nan"),
        "count": int(n),
        "per_k_mean": np.where(count > 0, total / np.maximum(count, 1), np.nan),
    }
