"""Quadrotors landing on one pad (paper V.C, Fig. 2): N quadrotors under their legacy landing controller,
optionally supervised by a `kcbf.safety.landing.LandingCBFFilter`, in the world simulator (ground effect).

A quadrotor has landed when z <= land_altitude (0.05 m, as the authors' code). It is then switched off and
taken off the pad: it no longer moves and is no longer anyone's neighbour. The pad cannot hold more than one
quadrotor at a time under both barriers (conf/scenario/landing.yaml's ground barrier z >= 0.04 + 5 (x^2 + y^2)
lets a quadrotor reach z = 0.05 only within 4.5 cm of the pad centre, and two quadrotors must stay 0.15 m
apart), so the quadrotors land one after the other.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from kcbf.safety.barriers import GroundParaboloid

if TYPE_CHECKING:
    from kcbf.safety.landing import LandingCBFFilter
    from kcbf.systems.quadrotor import Quadrotor

__all__ = ["LandingRollout", "hover_starts", "run_landing_episode", "landing_metrics"]


@dataclass
class LandingRollout:
    """A landing episode.

    Attributes:
        t: (T+1,) control instants (s).
        x: (T+1, N, n) states at them.
        u: (T, N, m) applied inputs.
        u_nominal: (T, N, m) legacy inputs.
        fallback: (T, N) bool, the filter applied the backup.
        intervened: (T, N) bool, the filter changed the input.
        active: (T, N) bool, airborne at the step.
        landed: (N,) bool.
        t_land: (N,) touchdown time (s; NaN if never).
        impact: (N,) touchdown speed |v| (m/s; NaN if never).
        impact_vz: (N,) vertical speed at touchdown (m/s).
        control_step_time: (T,) the filter's time per step, all agents together (s).
        reasons: the first fallback reason per agent.
        certificate_steps: {kind: airborne agent-steps whose certificate was of that kind} (`FilterInfo.
            certificate`, `kcbf.bounds.kinds`; {} without filter).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_nominal: np.ndarray
    fallback: np.ndarray
    intervened: np.ndarray
    active: np.ndarray
    landed: np.ndarray
    t_land: np.ndarray
    impact: np.ndarray
    impact_vz: np.ndarray
    control_step_time: np.ndarray
    reasons: list = field(default_factory=list)
    certificate_steps: dict = field(default_factory=dict)


def hover_starts(system: Quadrotor, positions: ArrayLike) -> np.ndarray:
    """Hovering states: level, at rest, rotors at hover speed.

    Args:
        system: the quadrotor (its hover speed).
        positions: (N, 3) positions (m).

    Returns:
        (N, 16) states.

    Raises:
        ValueError: positions that are not finite [x, y, z] triples (naming `scenario.starts`).
    """
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise ValueError(
            f"scenario.starts: expected a list of [x, y, z] positions, got {np.asarray(positions).tolist()}"
        )
    X = np.zeros((P.shape[0], system.n))
    X[:, :3] = P
    X[:, 12:16] = system.hover_speed
    return X


def _world_step(system, X: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
    from kcbf.systems.quadrotor_np import world_step_drawn_np

    return world_step_drawn_np(system, X, U, dt)


def run_landing_episode(
    world: Quadrotor,
    legacy: Callable[[float, np.ndarray], np.ndarray],
    starts: np.ndarray,
    filt: LandingCBFFilter | None = None,
    duration: float = 8.0,
    dt: float = 5e-3,
    land_altitude: float = 0.05,
    progress: bool = False,
) -> LandingRollout:
    """Simulate until every quadrotor has landed or `duration` has passed.

    Args:
        world: the world `Quadrotor` (ground effect as configured).
        legacy: a controller of all agents, legacy(t, X (N, n)) -> U0 (N, m) (`kcbf.legacy.LandingPD`).
        starts: (N, 16) initial states.
        filt: `LandingCBFFilter` or None (legacy alone).
        duration: longest episode (s).
        dt: control period (s); the input is held over it.
        land_altitude: a quadrotor at or below this altitude has landed (m).
        progress: show a tqdm progress bar.

    Returns:
        The rollout.

    Raises:
        ValueError: duration or dt not positive.
    """
    X = np.array(starts, dtype=np.float64)
    N = X.shape[0]
    if hasattr(world, "reset_noise"):
        world.reset_noise()  # every episode sees the same seeded noise (system.noise_seed)
    if not (duration > 0 and dt > 0):
        raise ValueError(f"scenario: duration and dt must be positive, got {duration}, {dt}")
    n_steps = int(round(duration / dt))
    landed = np.zeros(N, dtype=bool)
    t_land = np.full(N, np.nan)
    impact = np.full(N, np.nan)
    impact_vz = np.full(N, np.nan)
    xs, us, u0s, fbs, ivs, acts, cst = [X.copy()], [], [], [], [], [], []
    reasons = [""] * N
    kinds: dict[str, int] = {}  # airborne agent-steps by certificate kind
    bar = tqdm(total=n_steps, desc="landing", disable=not progress, leave=False)
    for step in range(n_steps):
        active = ~landed
        U0 = legacy(step * dt, X)
        fb = np.zeros(N, dtype=bool)
        if filt is not None:
            t0 = time.perf_counter()
            U, infos = filt(X, U0, active)
            cst.append(time.perf_counter() - t0)
            for i, info in enumerate(infos):
                fb[i] = info.fallback
                if active[i]:
                    kinds[info.certificate] = kinds.get(info.certificate, 0) + 1
                if info.fallback and not reasons[i]:
                    reasons[i] = f"t={step * dt:.3f}s: {info.reason}"
        else:
            U = U0
            cst.append(np.nan)
        Xn = X.copy()
        if active.any():
            Xn[active] = _world_step(world, X[active], U[active], dt)
        X = Xn
        t = (step + 1) * dt
        new = active & (X[:, 2] <= land_altitude)
        t_land[new] = t
        impact[new] = np.linalg.norm(X[new, 6:9], axis=1)
        impact_vz[new] = X[new, 8]
        landed |= new
        xs.append(X.copy())
        us.append(U)
        u0s.append(U0)
        fbs.append(fb)
        ivs.append(active & (np.abs(U - U0).max(axis=1) > 1e-3))
        acts.append(active)
        bar.update(1)
        if landed.all():
            break
        if not np.isfinite(X).all():
            raise FloatingPointError(f"landing: world state became non-finite at t = {t:.3f} s")
    bar.close()
    T = len(us)
    return LandingRollout(
        t=np.arange(T + 1) * dt,
        x=np.stack(xs),
        u=np.stack(us),
        u_nominal=np.stack(u0s),
        fallback=np.stack(fbs),
        intervened=np.stack(ivs),
        active=np.stack(acts),
        landed=landed,
        t_land=t_land,
        impact=impact,
        impact_vz=impact_vz,
        control_step_time=np.asarray(cst),
        reasons=reasons,
        certificate_steps=kinds,
    )


def landing_metrics(roll: LandingRollout, ground: GroundParaboloid | Mapping | None,
                    d_min: float = 0.15) -> dict:
    """Landing metrics from the true states (positions x[..., :3]).

    Args:
        roll: the episode.
        ground: the ground barrier the minimum TRUE barrier z - z0 - c (x^2 + y^2) while airborne is taken
            of: a `GroundParaboloid`, a mapping {z0, curvature}, or None (no ground barrier: NaN).
        d_min: pairs closer than this (m) count as collisions.

    Returns:
        {"quadrotors": one dict per quadrotor (landed, landing time, impact speed |v| and v_z, min ground
        barrier, min distance to any other airborne quadrotor, share of steps the filter changed the input,
        fallback steps, first fallback reason)} and the summary over them (all_landed, max impact speed,
        min pairwise distance, collisions, min ground barrier, duration, final positions, median control
        step in ms).
    """
    ground = GroundParaboloid.from_config(ground)
    X, act = roll.x[:-1], roll.active
    N = X.shape[1]
    if ground is not None:
        hg = ground.h(X[..., :3])
        hg_next = ground.h(roll.x[1:, :, :3])  # include the touchdown sample itself
    P = roll.x[1:, :, :3]
    D = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)  # (T, N, N)
    both = act[:, :, None] & act[:, None, :] & ~np.eye(N, dtype=bool)
    out = {"quadrotors": []}
    for i in range(N):
        a = act[:, i]
        dmin = float(np.where(both[:, i], D[:, i], np.inf).min()) if both[:, i].any() else float("inf")
        out["quadrotors"].append(
            {
                "landed": bool(roll.landed[i]),
                "landing_time_s": float(roll.t_land[i]),
                "impact_speed_m_s": float(roll.impact[i]),
                "impact_vz_m_s": float(roll.impact_vz[i]),
                "min_ground_barrier": float(
                    min(hg[a, i].min(initial=np.inf), hg_next[a, i].min(initial=np.inf))
                ) if ground is not None else float("nan"),
                "min_pairwise_distance_m": dmin,
                "intervention": float(roll.intervened[a, i].mean()) if a.any() else 0.0,
                "fallback_steps": int(roll.fallback[a, i].sum()),
                "first_fallback": roll.reasons[i],
            }
        )
    q = out["quadrotors"]
    out["all_landed"] = all(r["landed"] for r in q)
    out["max_impact_speed_m_s"] = max((r["impact_speed_m_s"] for r in q if r["landed"]), default=float("nan"))
    out["min_pairwise_distance_m"] = min(r["min_pairwise_distance_m"] for r in q)
    pair_min = np.where(both, D, np.inf).min(axis=0)  # (N, N)
    out["collisions"] = int(np.triu(pair_min < d_min, 1).sum())  # pairs that came closer than d_min
    out["min_ground_barrier"] = (min(r["min_ground_barrier"] for r in q) if ground is not None
                                 else float("nan"))
    out["duration_s"] = float(roll.t[-1])
    out["final_positions"] = roll.x[-1, :, :3].tolist()
    cs = roll.control_step_time[np.isfinite(roll.control_step_time)]
    out["control_step_ms_median"] = float(np.median(cs) * 1e3) if cs.size else float("nan")
    return out
