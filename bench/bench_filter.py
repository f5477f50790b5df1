"""Filter step benchmark: lift + predict + bound + QP, single Dubins agent (K = 16), through the direct
Clarabel path (data updated in place) and the cvxpy Parameter (DPP) path, on the same states.

    python bench/bench_filter.py [--checkpoint PATH] [--calls N]
"""

from __future__ import annotations

import argparse

import numpy as np
from common import controller, machine, peak_rss_mb, stats, write

from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=500)
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    obstacles = [CircleObstacle(0.5, 0.0, 0.05)]
    filters = {b: RobustCBFFilter(ctrl, obstacles, alpha=2.0, backend=b) for b in ("clarabel", "cvxpy")}
    rng = np.random.default_rng(0)
    xs = np.c_[rng.uniform(-0.5, 0.3, 500), rng.uniform(-0.2, 0.2, 500), rng.uniform(0, 0.15, 500),
               rng.uniform(-0.5, 0.5, 500)]
    u0 = np.array([0.05, 0.0])
    for f in filters.values():
        for x in xs[:20]:
            f(x, u0)
    step = {b: [] for b in filters}
    solve = {b: [] for b in filters}
    max_diff, fallbacks, active = 0.0, 0, 0
    for i in range(args.calls):
        x = xs[i % len(xs)]
        out = {}
        for b, f in filters.items():
            u, info = f(x, u0)
            out[b] = (u, info)
            step[b].append(info.step_time)
            if np.isfinite(info.solve_time):
                solve[b].append(info.solve_time)
        (ua, ia), (ub, ib) = out["clarabel"], out["cvxpy"]
        fallbacks += ia.fallback
        active += ia.n_active > 0
        if not (ia.fallback or ib.fallback):
            max_diff = max(max_diff, float(np.abs(ua - ub).max()))
    res = {"machine": machine(), "K": ctrl.K, "calls": args.calls, "fallback_share": fallbacks / args.calls,
           "active_share": active / args.calls, "max_input_difference_between_paths": max_diff,
           "peak_rss_mb": peak_rss_mb()}
    for b in filters:
        res[b] = {"step": stats(step[b]), "qp_solve": stats(solve[b])}
    md = [f"Filter step, Dubins single agent, K = {ctrl.K}, one obstacle, {res['machine']['date']}, "
          f"{res['machine']['cpu']}", "",
          "| QP path | step median ms | step p99 ms | QP solve median ms | QP solve p99 ms |", "|---|---|---|---|---|"]
    for b in filters:
        r = res[b]
        md.append(f"| {b} | {r['step']['median_ms']:.3f} | {r['step']['p99_ms']:.3f} | {r['qp_solve']['median_ms']:.3f} | "
                  f"{r['qp_solve']['p99_ms']:.3f} |")
    md += ["", f"same input from both paths: max |u_clarabel - u_cvxpy| = {max_diff:.1e}; states with an active "
               f"constraint {100 * res['active_share']:.0f}%, fallbacks {100 * res['fallback_share']:.0f}%; "
               f"peak RSS {res['peak_rss_mb']:.0f} MB"]
    write("filter_step", res, "\n".join(md))


if __name__ == "__main__":
    main()
