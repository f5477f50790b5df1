"""Benchmark: time per control step of the decentralised filter for N robots (ONE batched prediction of all
agents' backup trajectories + the tensor assembly of all constraint rows + N per-agent QPs), measured over
whole swap episodes (robots on a circle, through the centre and back), so the crowded phase is included.
Figures, not tests.

    python bench/bench_swarm.py [--checkpoint PATH] [--agents 5 10 20 50] [--max-steps 1500] [--json OUT]

The circle grows with N so that neighbours start 0.5 m apart (radius max(0.8, 0.5 N / (2 pi))); 10 robots
are the README's 0.8 m swap. Trains a Dubins controller in a temporary folder when no checkpoint is given.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from common import controller

from kcbf.eval.metrics import swarm_metrics
from kcbf.safety.multi_agent import DecentralisedCBFFilter
from kcbf.sim.multi_agent import make_swap_legacies, run_swarm_episode, swap_layout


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


def bench(ctrl, N: int, max_steps: int, alpha: float = 1.1, seed: int = 0) -> dict:
    radius = max(0.8, 0.5 * N / (2 * np.pi))
    starts, goals = swap_layout(
        N, radius, position_noise=0.03, heading_noise=0.12, rng=np.random.default_rng(seed)
    )
    legacies = make_swap_legacies(
        ctrl.system, starts, goals, detour_after=2.0, detour_time=2.0, detour_angle=2.0
    )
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--agents", type=int, nargs="+", default=[5, 10, 20, 50])
    ap.add_argument("--max-steps", type=int, default=1500)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"
    rows = [bench(ctrl, N, args.max_steps) for N in args.agents]
    print(
        f"kcbf swarm benchmark ({machine}, {time.strftime('%Y-%m-%d')}), Dubins, K = {ctrl.K}, "
        "whole swap episodes"
    )
    print(
        "| robots | circle radius m | control steps | step ms median (all agents) | p99 | max | per agent ms "
        "| batched predict ms | row assembly ms | N QPs ms | neighbours mean / max | collisions | completed |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['N']} | {r['radius_m']:.2f} | {r['steps']} | {r['step_ms_median']:.2f} | "
            f"{r['step_ms_p99']:.2f} | "
            f"{r['step_ms_max']:.1f} | {r['per_agent_ms_median']:.3f} | {r['predict_ms_median']:.2f} | "
            f"{r['assemble_ms_median']:.2f} | {r['qp_ms_median']:.2f} | {r['neighbours_mean']:.1f} / "
            f"{r['neighbours_max']} | {r['collisions']} | {r['completion_rate']:.0%} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "K": ctrl.K, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
