"""Multi-agent closed loop (paper V.B): N robots, each with its own legacy controller, supervised by a
decentralised filter; the world steps all agents at once with the exact batched `system.step`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm.auto import tqdm

from kcbf.legacy.dubins import GoToGoalAndReturn
from kcbf.sim.closed_loop import Rollout, control_grid

if TYPE_CHECKING:
    from kcbf.safety.multi_agent import DecentralisedCBFFilter
    from kcbf.systems.base import ControlAffineSystem
    from kcbf.systems.dubins import DubinsCar

__all__ = ["SwarmRollout", "swap_layout", "make_swap_legacies", "run_swarm_episode"]


@dataclass
class SwarmRollout(Rollout):
    """`Rollout` of N agents (the shapes of `Rollout` with N > 1), and more.

    Attributes:
        phase: (T-1, N) legacy phase at each control step (0 to goal, 1 back, 2 done).
        control_step_time: (T-1,) filter wall time per control step, all agents together (NaN without
            filter).
        predict_time: (T-1,) of it, the batched prediction.
        neighbours: (T-1, N) neighbours in each QP.
        starts: (N, n) initial states.
        goals: (N, 2) goals.
        stopped: why the episode ended ("done", "deadlock", "duration").
        deadlock_at: time the deadlock was declared (None if none).
        stalled: (N,) bool, the robots without progress then.
    """

    phase: np.ndarray | None = None
    control_step_time: np.ndarray | None = None
    predict_time: np.ndarray | None = None
    neighbours: np.ndarray | None = None
    starts: np.ndarray | None = None
    goals: np.ndarray | None = None
    stopped: str = ""
    deadlock_at: float | None = None
    stalled: np.ndarray | None = None


def swap_layout(
    n_agents: int,
    radius: float,
    center: Sequence[float] = (0.0, 0.0),
    angle0: float = 0.0,
    speed: float = 0.0,
    position_noise: float = 0.0,
    heading_noise: float = 0.0,
    goal_offset: float | str = "auto",
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's swap: robots equally spaced on a circle (angles angle0 + 2 pi i / N), heading to the
    centre; each robot's goal is its (perturbed) start rotated about the centre by pi + `goal_offset`.

    goal_offset "auto": 0 (the antipodal point) for odd N, where antipodal points lie halfway between two
    starts; pi / N for even N, where the antipodal point IS another robot's start: a robot that is home
    first would park on its partner's goal (0.05 m tolerance < 0.16 m separation) and the task could never
    complete.

    Args:
        n_agents: N (>= 1).
        radius: the circle's radius (m).
        center: the circle's centre [X, Y].
        angle0: the first robot's angle (rad).
        speed: the robots' initial speed.
        position_noise: start positions are perturbed uniformly in a disc of this radius (m).
        heading_noise: headings are perturbed uniformly in +- this (rad).
        goal_offset: the goals' extra rotation (rad), or "auto" (above).
        rng: the generator of the perturbations (None: a fresh unseeded one).

    Returns:
        starts (N, 4) [X, Y, v, theta] and goals (N, 2).

    Raises:
        ValueError: N not an integer >= 1, a radius that is not positive, negative noise, a bad centre.
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
        raise ValueError(f"scenario.n_agents: must be an integer >= 1, got {n_agents!r}")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"scenario.radius: must be a positive number, got {radius}")
    if not (position_noise >= 0 and heading_noise >= 0):
        raise ValueError("scenario.start_noise: position and heading must be >= 0")
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (2,):
        raise ValueError(f"scenario.center: expected [X, Y], got {list(np.ravel(center))}")
    ang = angle0 + 2 * np.pi * np.arange(n_agents) / n_agents
    p = c + radius * np.c_[np.cos(ang), np.sin(ang)]
    th = ang + np.pi
    if position_noise > 0 or heading_noise > 0:
        rng = rng if rng is not None else np.random.default_rng()
        r = position_noise * np.sqrt(rng.uniform(size=n_agents))
        phi = rng.uniform(0, 2 * np.pi, size=n_agents)
        p = p + r[:, None] * np.c_[np.cos(phi), np.sin(phi)]
        th = th + rng.uniform(-heading_noise, heading_noise, size=n_agents)
    th = (th + np.pi) % (2 * np.pi) - np.pi
    if goal_offset == "auto":
        goal_offset = 0.0 if n_agents % 2 else np.pi / n_agents
    rot = np.pi + float(goal_offset)
    Rm = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    starts = np.c_[p, np.full(n_agents, float(speed)), th]
    goals = c + (p - c) @ Rm.T
    return starts, goals


def make_swap_legacies(
    system: DubinsCar, starts: np.ndarray, goals: np.ndarray, return_to_start: bool = True, **kw: Any
) -> list[GoToGoalAndReturn]:
    """One `GoToGoalAndReturn` per robot.

    Args:
        system: the Dubins car.
        starts: (N, 4) starts.
        goals: (N, 2) goals.
        return_to_start: each robot drives back after its goal.
        **kw: the controllers' other options (``scenario.legacy``).

    Returns:
        The N controllers.

    Raises:
        ValueError: an option the controller does not take (naming ``scenario.legacy``).
    """
    try:
        return [
            GoToGoalAndReturn(g, system, s, return_to_start=return_to_start, **kw)
            for s, g in zip(starts, goals, strict=True)
        ]
    except TypeError as exc:  # an unknown key in scenario.legacy
        raise ValueError(f"scenario.legacy: {exc}") from exc


def run_swarm_episode(
    system: ControlAffineSystem,
    X0: np.ndarray,
    legacies: list,
    filt: DecentralisedCBFFilter | None = None,
    duration: float = 60.0,
    dt: float = 0.1,
    ts: float = 0.02,
    progress: bool = False,
    stop_when_done: bool = True,
    deadlock_time: float | None = 10.0,
    progress_tol: float = 0.02,
    record_predictions: bool = True,
    backup_rate: str = "inner",
) -> SwarmRollout:
    """Simulate N agents: every `dt` each legacy input is computed from the agent's own state, the filter
    (a `DecentralisedCBFFilter`, or None for the unfiltered legacy controllers) maps all of them to applied
    inputs in one call, and the world advances all agents in inner steps `ts` with the exact batched step.

    The episode ends when every legacy controller is done (phase 2) and no robot moved in the last period.

    Deadlock: a robot makes progress when its distance to its current target drops `progress_tol` below the
    best so far in that phase. When every robot that is not done has made no progress for `deadlock_time`
    seconds, a deadlock is declared (`rollout.deadlock_at`) and the episode ends (None: never).

    An agent whose filter falls back runs its backup closed loop for the period: with `backup_rate="inner"`
    (default) pi is recomputed every inner step `ts` with the backup's stop rule, which is the flow the
    Koopman model learned and the filter certified; "outer" holds pi(x) over the whole period.
    `rollout.u` holds the input at the sample in both cases.

    Args:
        system: the world system.
        X0: (N, n) initial states.
        legacies: N callables (t, x (n,)) -> u0 (m,) with `phase` and `target`.
        filt: a `DecentralisedCBFFilter`, or None (the legacy controllers alone).
        duration: longest episode (s).
        dt: control period (s).
        ts: inner world step (s).
        progress: show a tqdm progress bar.
        stop_when_done: end when every robot is done and stopped.
        deadlock_time: seconds without progress that end the episode as a deadlock (None: never).
        progress_tol: the distance drop that counts as progress (m).
        record_predictions: keep every step's predictions and bounds (memory: T N (K+1) n).
        backup_rate: "inner" or "outer" (above).

    Returns:
        The rollout.

    Raises:
        ValueError: X0 not (N, n), not one legacy controller (or filter agent) per robot, a bad control grid
            or backup_rate.
    """
    X0 = np.asarray(X0, dtype=np.float64)
    if X0.ndim != 2 or X0.shape[1] != system.n:
        raise ValueError(f"X0: expected shape (N, {system.n}), got {X0.shape}")
    N = X0.shape[0]
    if len(legacies) != N:
        raise ValueError(f"legacies: expected {N} legacy controllers (one per agent), got {len(legacies)}")
    if filt is not None and getattr(filt, "N", N) != N:
        raise ValueError(f"filt: built for {filt.N} agents, the episode has {N}")
    n_steps, n_inner = control_grid(duration, dt, ts)
    K = filt.ctrl.K if filt is not None else 0
    backup = filt.ctrl.backup if (filt is not None and backup_rate == "inner") else None
    if backup_rate not in ("inner", "outer"):
        raise ValueError(f"backup_rate: must be 'inner' or 'outer', got {backup_rate!r}")
    pos = list(system.position_coords)
    xs, us, u0s, fine = [X0], [], [], [X0]
    fb, solve, step, preds, bounds, infos, phases, ctime, ptime, nbs = [], [], [], [], [], [], [], [], [], []
    best = np.array([np.linalg.norm(X0[i, pos] - lg.target) for i, lg in enumerate(legacies)])
    last_progress = np.zeros(N)
    last_phase = np.array([lg.phase for lg in legacies])
    X = X0
    stopped, deadlock_at, stalled = "duration", None, np.zeros(N, dtype=bool)
    for it in tqdm(range(n_steps), desc="swarm", disable=not progress, unit="step"):
        t = it * dt
        U0 = np.stack([np.asarray(lg(t, X[i]), dtype=np.float64) for i, lg in enumerate(legacies)])
        phases.append([lg.phase for lg in legacies])
        if filt is not None:
            U, inf = filt(X, U0)
            fb.append([i.fallback for i in inf])
            solve.append([i.solve_time for i in inf])
            step.append([i.step_time for i in inf])
            nbs.append([i.extra.get("neighbours", 0) for i in inf])
            ctime.append(filt.last_timing.get("total", np.nan))
            ptime.append(filt.last_timing.get("predict", np.nan))
            bounds.append(filt.last_bound.copy())
            if record_predictions:
                preds.append(filt.last_prediction.copy())
            infos.append(inf)
        else:
            U = U0
            fb.append([False] * N)
            solve.append([np.nan] * N)
            step.append([np.nan] * N)
            nbs.append([0] * N)
            ctime.append(np.nan)
            ptime.append(np.nan)
        xt = torch.from_numpy(X)
        ut = torch.from_numpy(U)
        on_backup = torch.from_numpy(np.asarray(fb[-1], dtype=bool)) if backup is not None else None
        for _ in range(n_inner):
            if on_backup is not None and bool(on_backup.any()):
                # the certified fallback is the backup closed loop the model learned: pi recomputed every
                # inner step, with its stop rule (holding pi(x) over a whole period is a different input)
                ut = torch.where(on_backup[:, None], backup(xt), torch.from_numpy(U))
                xt = system.step(xt, ut, ts)
                xt = torch.where(on_backup[:, None], backup.snap(xt, ts), xt)
            else:
                xt = system.step(xt, ut, ts)
            fine.append(xt.numpy().copy())
        X = xt.numpy().copy()
        xs.append(X)
        us.append(U)
        u0s.append(U0)
        t_next = (it + 1) * dt
        ph = np.array([lg.phase for lg in legacies])
        done = ph == 2
        at_rest = np.abs(X[:, pos] - xs[-2][:, pos]).max() < 1e-7  # no robot moved 0.1 um in the period
        if stop_when_done and done.all() and at_rest:
            stopped = "done"
            break
        # progress bookkeeping for deadlock detection
        dist = np.array([np.linalg.norm(X[i, pos] - lg.target) for i, lg in enumerate(legacies)])
        reset = ph != last_phase
        best[reset] = dist[reset]
        last_progress[reset] = t_next
        better = dist < best - progress_tol
        best[better] = dist[better]
        last_progress[better] = t_next
        last_phase = ph
        if deadlock_time is not None and not done.all():
            stall = (~done) & (t_next - last_progress >= deadlock_time)
            if stall[~done].all():
                stopped, deadlock_at, stalled = "deadlock", t_next, stall
                break
    T = len(xs)
    n = system.n
    Na = np.asarray
    return SwarmRollout(
        t=np.arange(T) * dt,
        x=np.stack(xs),
        u=np.stack(us),
        u_nominal=np.stack(u0s),
        x_fine=np.stack(fine),
        fallback=Na(fb, dtype=bool),
        solve_time=Na(solve, dtype=float),
        step_time=Na(step, dtype=float),
        predictions=np.stack(preds) if preds else np.zeros((0, N, K + 1, n)),
        bounds=np.stack(bounds) if bounds else np.zeros((0, N, K + 1)),
        infos=infos,
        phase=Na(phases, dtype=np.int64),
        control_step_time=Na(ctime, dtype=float),
        predict_time=Na(ptime, dtype=float),
        neighbours=Na(nbs, dtype=np.int64),
        starts=X0.copy(),
        goals=np.stack([np.asarray(lg.goal, dtype=np.float64) for lg in legacies]),
        stopped=stopped,
        deadlock_at=deadlock_at,
        stalled=stalled,
    )
