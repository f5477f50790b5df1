"""Benchmark: time per control step of the decentralised filter for N Dubins robots (ONE batched prediction of
all agents' backup trajectories + the rows of the pairs a kd-tree finds within reach + N per-agent QPs), for
all agents together, on one core (OMP_NUM_THREADS=1). Figures, not tests.

    python bench/bench_swarm.py [--checkpoint PATH] [--agents 100 200 500 1000] [--steps 300] [--json OUT]
    python bench/bench_swarm.py --scenario swap [--agents 5 10 20 50] [--max-steps 1500]

traffic (default): crowded traffic that lasts. N robots start on a jittered grid in a square at the density
of the 10-robot swap (10 robots in the 0.8 m circle: 5 per m^2, neighbours ~0.45 m apart); each drives to a
random goal in the square (`GoToGoalAndReturn` with the swarm scenario's keep-right detour) and, once there,
to the next one, so the density stays that of the start for the whole run. Timed over `--steps` control
steps after 10 warm-up steps. Safety is checked from the TRUE states at every inner step (kd-tree on the
positions): collisions (pairs closer than d_min) must be 0. Deadlocks are counted, not hidden: a robot is
stalled when it got no 2 cm closer to its current goal for 10 s; the table gives how many robots were ever
stalled and how many are at the end, and how many goals were reached.

swap: the paper's swap on a circle scaled with N (radius max(0.8, 0.5 N / (2 pi)): neighbours 0.5 m apart at
the start), whole episodes, as before. Trains a Dubins controller in a temporary folder when no checkpoint is
given.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import controller  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from kcbf.eval.metrics import swarm_metrics  # noqa: E402
from kcbf.legacy.dubins import GoToGoalAndReturn  # noqa: E402
from kcbf.safety.multi_agent import DecentralisedCBFFilter  # noqa: E402
from kcbf.sim.multi_agent import make_swap_legacies, run_swarm_episode, swap_layout  # noqa: E402

SWAP_DENSITY = 10 / (math.pi * 0.8**2)  # robots per m^2 of the README's 10-robot swap
DETOUR = {"detour_after": 2.0, "detour_time": 2.0, "detour_angle": 2.0}  # the swarm scenario's legacy
D_MIN = 0.16
PROGRESS_TOL, STALL_S = 0.02, 10.0


def traffic_layout(N: int, rng: np.random.Generator, density: float = SWAP_DENSITY):
    """N starts (N, 4) on a jittered grid (a quarter cell of jitter: >= half a cell apart) in a square of
    N / density m^2 centred at 0, at rest, random headings; and the square's half side (m)."""
    side = math.sqrt(N / density)
    cols = math.ceil(math.sqrt(N))
    cell = side / cols
    cells = rng.permutation(cols * cols)[:N]
    xy = (np.c_[cells % cols, cells // cols] + 0.5) * cell - side / 2
    xy += rng.uniform(-cell / 4, cell / 4, (N, 2))
    starts = np.c_[xy, np.zeros(N), rng.uniform(-np.pi, np.pi, N)]
    return starts, side / 2


class Waypoints:
    """One robot's legacy controller in the traffic: `GoToGoalAndReturn` to a random goal in the square (no
    return), and on arrival to the next; `phase`, `target` and `goals_reached` for the bookkeeping."""

    def __init__(self, system, start: np.ndarray, half: float, rng: np.random.Generator):
        self.system, self.half, self.rng = system, half, rng
        self.goals_reached = 0
        self._new(start)

    def _new(self, x: np.ndarray) -> None:
        goal = self.rng.uniform(-self.half, self.half, 2)
        self.inner = GoToGoalAndReturn(goal, self.system, x, return_to_start=False, **DETOUR)

    @property
    def target(self) -> np.ndarray:
        return self.inner.goal

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        u = self.inner(t, x)
        if self.inner.phase == 2:  # arrived: the next goal
            self.goals_reached += 1
            self._new(x)
            u = self.inner(t, x)
        return u


def run_traffic(
    ctrl,
    N: int,
    steps: int,
    warmup: int = 10,
    seed: int = 0,
    alpha: float = 1.1,
    max_neighbours: int | None = None,
) -> dict:
    """`steps` timed control steps (after `warmup`) of the traffic with N robots -> the figures of one row."""
    rng = np.random.default_rng(seed)
    starts, half = traffic_layout(N, rng)
    legacies = [Waypoints(ctrl.system, s, half, rng) for s in starts]
    filt = DecentralisedCBFFilter(ctrl, N, [], alpha=alpha, d_min=D_MIN, max_neighbours=max_neighbours)
    system, backup, Ts, ts = ctrl.system, ctrl.backup, ctrl.Ts, ctrl.ts
    n_inner = round(Ts / ts)
    X = starts.copy()
    timing = {k: [] for k in ("total", "predict", "assemble", "qp")}
    fallbacks, neighbours, reasons = 0, [], {}
    min_dist, collisions = math.inf, 0
    best = np.linalg.norm(X[:, :2] - np.stack([lg.target for lg in legacies]), axis=1)
    last_progress, ever_stalled = np.zeros(N), np.zeros(N, dtype=bool)
    goal_ids = np.array([id(lg.inner) for lg in legacies])
    wall0 = time.perf_counter()
    for it in range(warmup + steps):
        t = it * Ts
        U0 = np.stack([lg(t, X[i]) for i, lg in enumerate(legacies)])
        U, infos = filt(X, U0)
        if it >= warmup:
            for k in timing:
                timing[k].append(filt.last_timing[k])
            neighbours.append(np.mean([i.extra["neighbours"] for i in infos]))
        fb = np.array([i.fallback for i in infos])
        fallbacks += int(fb.sum())
        for i in np.flatnonzero(fb).tolist():
            key = infos[i].reason.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
        # the world: exact ZOH steps; an agent on its backup runs the backup closed loop at the inner rate
        xt, on_backup = torch.from_numpy(X), torch.from_numpy(fb)
        for _ in range(n_inner):
            ut = torch.where(on_backup[:, None], backup(xt), torch.from_numpy(U)) if fb.any() else None
            xt = system.step(xt, torch.from_numpy(U) if ut is None else ut, ts)
            if fb.any():
                xt = torch.where(on_backup[:, None], backup.snap(xt, ts), xt)
            p = xt.numpy()[:, :2]
            tree = cKDTree(p)
            collisions += len(tree.query_pairs(D_MIN))
            d, _ = tree.query(p, k=2)
            min_dist = min(min_dist, float(d[:, 1].min()))
        X = xt.numpy().copy()
        # deadlock bookkeeping: progress towards the current goal (reset when the goal changes)
        ids = np.array([id(lg.inner) for lg in legacies])
        dist = np.linalg.norm(X[:, :2] - np.stack([lg.target for lg in legacies]), axis=1)
        new = ids != goal_ids
        best[new], last_progress[new], goal_ids = dist[new], t + Ts, ids
        better = dist < best - PROGRESS_TOL
        best[better], last_progress[better] = dist[better], t + Ts
        ever_stalled |= (t + Ts - last_progress) >= STALL_S
    wall = time.perf_counter() - wall0
    ms = {k: np.array(v) * 1e3 for k, v in timing.items()}
    stalled_end = int(((warmup + steps) * Ts - last_progress >= STALL_S).sum())
    return {
        "N": N,
        "square_side_m": 2 * half,
        "density_per_m2": N / (2 * half) ** 2,
        "steps": steps,
        "wall_s": wall,
        "step_ms_median": float(np.median(ms["total"])),
        "step_ms_p99": float(np.percentile(ms["total"], 99)),
        "step_ms_max": float(ms["total"].max()),
        "per_agent_us_median": float(np.median(ms["total"]) / N * 1e3),
        "predict_ms_median": float(np.median(ms["predict"])),
        "assemble_ms_median": float(np.median(ms["assemble"])),
        "qp_ms_median": float(np.median(ms["qp"])),
        "neighbours_mean": float(np.mean(neighbours)),
        "collisions": collisions,
        "min_distance_m": min_dist,
        "fallback_agent_steps": fallbacks,
        "fallback_reasons": reasons,
        "goals_reached": int(sum(lg.goals_reached for lg in legacies)),
        "robots_ever_stalled": int(ever_stalled.sum()),
        "robots_stalled_at_end": stalled_end,
        "load_average": os.getloadavg()[0],
    }


def traffic_table(rows: list[dict], machine: str, K: int) -> str:
    md = [
        f"Swarm, crowded traffic ({machine}, {time.strftime('%Y-%m-%d')}), Dubins, K = {K}, "
        f"{rows[0]['density_per_m2']:.1f} robots per m^2, d_min = {D_MIN} m, one process, "
        f"OMP_NUM_THREADS=1",
        "",
        "| robots | square m | steps timed | step ms median (all agents) | p99 | max | per agent us | "
        "predict + bound ms | rows ms | QPs ms | neighbours mean | collisions | min distance m | "
        "fallback agent-steps | goals reached | robots stalled ever / at end |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['N']} | {r['square_side_m']:.1f} | {r['steps']} | {r['step_ms_median']:.1f} | "
            f"{r['step_ms_p99']:.1f} | {r['step_ms_max']:.1f} | {r['per_agent_us_median']:.0f} | "
            f"{r['predict_ms_median']:.1f} | {r['assemble_ms_median']:.1f} | {r['qp_ms_median']:.1f} | "
            f"{r['neighbours_mean']:.1f} | {r['collisions']} | {r['min_distance_m']:.3f} | "
            f"{r['fallback_agent_steps']} | {r['goals_reached']} | {r['robots_ever_stalled']} / "
            f"{r['robots_stalled_at_end']} |"
        )
    return "\n".join(md)


# ---- the swap (whole episodes) -------------------------------------------------------------------------
class _Recorder:
    """Wraps the filter and keeps its own timing breakdown (`last_timing`) of every control step."""

    def __init__(self, filt: DecentralisedCBFFilter):
        self.filt = filt
        self.timing: dict[str, list[float]] = {"total": [], "predict": [], "assemble": [], "qp": []}

    def __call__(self, X, U0):
        out = self.filt(X, U0)
        for k, v in self.timing.items():
            v.append(self.filt.last_timing[k])
        return out

    def __getattr__(self, name):
        return getattr(self.filt, name)


def bench_swap(ctrl, N: int, max_steps: int, alpha: float = 1.1, seed: int = 0) -> dict:
    radius = max(0.8, 0.5 * N / (2 * np.pi))
    starts, goals = swap_layout(
        N, radius, position_noise=0.03, heading_noise=0.12, rng=np.random.default_rng(seed)
    )
    legacies = make_swap_legacies(ctrl.system, starts, goals, **DETOUR)
    filt = _Recorder(DecentralisedCBFFilter(ctrl, N, [], alpha=alpha))
    duration = min(max_steps * ctrl.Ts, 2 * (2 * radius) / ctrl.system.max_speed + 40.0)
    t0 = time.perf_counter()
    roll = run_swarm_episode(
        ctrl.system,
        starts,
        legacies,
        filt,
        duration=duration,
        dt=ctrl.Ts,
        ts=ctrl.ts,
        record_predictions=False,
    )
    wall = time.perf_counter() - t0
    m = swarm_metrics(roll, [], legacies)
    ms = {k: np.array(v) * 1e3 for k, v in filt.timing.items()}
    return {
        "N": N,
        "radius_m": radius,
        "steps": int(roll.u.shape[0]),
        "wall_s": wall,
        "step_ms_median": float(np.median(ms["total"])),
        "step_ms_mean": float(ms["total"].mean()),
        "step_ms_p99": float(np.percentile(ms["total"], 99)),
        "step_ms_max": float(ms["total"].max()),
        "per_agent_ms_median": float(np.median(ms["total"]) / N),
        "predict_ms_median": float(np.median(ms["predict"])),
        "assemble_ms_median": float(np.median(ms["assemble"])),
        "qp_ms_median": float(np.median(ms["qp"])),
        "qp_per_agent_ms_median": float(np.median(ms["qp"]) / N),
        "neighbours_mean": m.get("neighbours_mean", 0.0),
        "neighbours_max": m.get("neighbours_max", 0),
        "collisions": m["collisions"],
        "min_pairwise_distance_m": m.get("min_pairwise_distance_m", np.inf),
        "completion_rate": m["completion_rate"],
        "stopped": m["stopped"],
    }


def swap_table(rows: list[dict], machine: str, K: int) -> str:
    md = [
        f"kcbf swarm benchmark ({machine}, {time.strftime('%Y-%m-%d')}), Dubins, K = {K}, whole swap "
        "episodes",
        "| robots | circle radius m | control steps | step ms median (all agents) | p99 | max | per agent ms "
        "| batched predict ms | row assembly ms | N QPs ms | neighbours mean / max | collisions "
        "| completed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['N']} | {r['radius_m']:.2f} | {r['steps']} | {r['step_ms_median']:.2f} | "
            f"{r['step_ms_p99']:.2f} | {r['step_ms_max']:.1f} | {r['per_agent_ms_median']:.3f} | "
            f"{r['predict_ms_median']:.2f} | {r['assemble_ms_median']:.2f} | {r['qp_ms_median']:.2f} | "
            f"{r['neighbours_mean']:.1f} / {r['neighbours_max']} | {r['collisions']} | "
            f"{r['completion_rate']:.0%} |"
        )
    return "\n".join(md)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--scenario", choices=("traffic", "swap"), default="traffic")
    ap.add_argument("--agents", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=300, help="timed control steps (traffic)")
    ap.add_argument("--max-steps", type=int, default=1500, help="episode limit (swap)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch thread(s)"
    )
    if args.scenario == "traffic":
        rows = [run_traffic(ctrl, N, args.steps) for N in (args.agents or [100, 200, 500, 1000])]
        md = traffic_table(rows, machine, ctrl.K)
    else:
        rows = [bench_swap(ctrl, N, args.max_steps) for N in (args.agents or [5, 10, 20, 50])]
        md = swap_table(rows, machine, ctrl.K)
    print(md)
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "K": ctrl.K, "rows": rows}, indent=2))
        Path(args.json).with_suffix(".md").write_text(md + "\n")


if __name__ == "__main__":
    main()
