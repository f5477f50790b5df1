"""Filter step benchmark, three quadrotors (K = 100): prediction for all agents + margins + rows + three QPs,
through the exact active-set path (the default), the direct Clarabel path and the cvxpy DPP path, on the same
states (those of a landing, variant 3, recorded under the default filter).

    python bench/bench_landing.py [--checkpoint PATH] [--steps N] [--block B]

Without --checkpoint a landing controller is trained first (experiment=quadrotor_landing, ~2 min).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import machine, peak_rss_mb, stats, write

from kcbf import pipeline
from kcbf.config import load_config
from kcbf.export import load_controller
from kcbf.legacy import LandingPD
from kcbf.sim.landing import hover_starts
from kcbf.systems.quadrotor_np import world_step_np

BACKENDS = ("active_set", "clarabel", "cvxpy")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--block", type=int, default=25, help="consecutive steps of one path per turn")
    args = ap.parse_args()
    cfg = load_config(["progress=false", "logger=none", "experiment=quadrotor_landing"])
    if args.checkpoint is None:
        tmp = Path(tempfile.mkdtemp())
        pipeline.train(cfg, tmp)
        args.checkpoint = str(tmp / "controller.pt")
    ctrl = load_controller(args.checkpoint, system="quadrotor")
    world, _ = pipeline.make_world(cfg)
    legacy = LandingPD(world)
    scenario = pipeline.make_scenario(cfg)
    filters = {}
    for backend in BACKENDS:
        cfg.filter.backend = backend
        filters[backend] = scenario.build_filter(ctrl, world, cfg.filter, 3)
    # the landing's states, under the default (active-set) filter
    X = hover_starts(world, [[0.1299, -0.075, 1.0], [0.0, 0.15, 1.5], [-0.1299, -0.075, 2.0]])
    Xs, U0s = [], []
    for _ in range(args.steps):
        U0 = legacy(0.0, X)
        Xs.append(X.copy())
        U0s.append(U0)
        U, _ = filters["active_set"](X, U0)
        X = world_step_np(world, X, U, 0.005)
    # the paths in turns of `block` steps on those states
    step = {b: [] for b in filters}
    parts = {b: {k: [] for k in ("predict", "qp")} for b in filters}
    for s0 in range(0, args.steps, args.block):
        for b, f in filters.items():
            for t in range(s0, min(s0 + args.block, args.steps)):
                f(Xs[t], U0s[t])
                step[b].append(f.last_timing["total"])
                parts[b]["predict"].append(f.last_timing["predict"])
                parts[b]["qp"].append(f.last_timing["qp"])
    max_diff = {b: 0.0 for b in filters if b != "clarabel"}
    fallbacks = 0
    for t in range(args.steps):
        Ur, ir = filters["clarabel"](Xs[t], U0s[t])
        fallbacks += sum(i.fallback for i in ir)
        for b in max_diff:
            Ub, ib = filters[b](Xs[t], U0s[t])
            for j in range(3):
                if not (ir[j].fallback or ib[j].fallback):
                    max_diff[b] = max(max_diff[b], float(np.abs(Ub[j] - Ur[j]).max()))
    res = {
        "machine": machine(),
        "K": ctrl.K,
        "agents": 3,
        "steps": args.steps,
        "block": args.block,
        "fallback_share": fallbacks / (3 * args.steps),
        "max_input_difference_to_clarabel_V": max_diff,
        "peak_rss_mb": peak_rss_mb(),
        **{b: stats(step[b]) for b in filters},
        "parts": {b: {k: stats(v) for k, v in parts[b].items()} for b in filters},
    }
    md = [
        f"Filter step, three quadrotors, K = {ctrl.K} (all agents together), {res['machine']['date']}, "
        f"{res['machine']['cpu']}; {args.steps} steps of a landing, paths in turns of {args.block} steps",
        "",
        "| QP path | step median ms | step p99 ms | prediction + margins median ms | three QPs median ms |",
        "|---|---|---|---|---|",
    ]
    for b in filters:
        pa = res["parts"][b]
        md.append(f"| {b} | {res[b]['median_ms']:.2f} | {res[b]['p99_ms']:.2f} | "
                  f"{pa['predict']['median_ms']:.2f} | {pa['qp']['median_ms']:.2f} |")
    md += [
        "",
        "same input as Clarabel's: "
        + ", ".join(f"max |u_{b} - u_clarabel| = {v:.1e} V" for b, v in max_diff.items())
        + f"; fallback share {100 * res['fallback_share']:.1f}%; peak RSS {res['peak_rss_mb']:.0f} MB",
    ]
    write("filter_step_landing", res, "\n".join(md))


if __name__ == "__main__":
    main()
