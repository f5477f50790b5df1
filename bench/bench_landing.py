"""Filter step benchmark, three quadrotors (K = 100): prediction for all agents + margins + rows + three QPs,
through the direct Clarabel path and the cvxpy DPP path, on the same states (those of a landing, variant 3).

    python bench/bench_landing.py [--checkpoint PATH] [--steps N]

Without --checkpoint a landing controller is trained first (experiment=quadrotor_landing, ~2 min).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from common import machine, peak_rss_mb, stats, write

from kcbf import pipeline, pipeline_landing
from kcbf.config import load_config
from kcbf.controllers.quadrotor import LandingPD
from kcbf.export import load_controller
from kcbf.sim.landing import hover_starts
from kcbf.systems.quadrotor_np import world_step_np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    cfg = load_config(["progress=false", "logger=none", "experiment=quadrotor_landing"])
    if args.checkpoint is None:
        tmp = Path(tempfile.mkdtemp())
        pipeline_landing.train_landing(cfg, tmp)
        args.checkpoint = str(tmp / "controller.pt")
    ctrl = load_controller(args.checkpoint, system="quadrotor")
    world, _ = pipeline.make_world(cfg)
    legacy = LandingPD(world)
    filters = {}
    for backend in ("clarabel", "cvxpy"):
        cfg.filter.backend = backend
        filters[backend] = pipeline_landing.make_landing_filter(cfg, ctrl, 3, 3)
    X = hover_starts(world, [[0.1299, -0.075, 1.0], [0.0, 0.15, 1.5], [-0.1299, -0.075, 2.0]])
    step = {b: [] for b in filters}
    parts = {k: [] for k in ("predict", "qp")}
    max_diff = 0.0
    for _ in range(args.steps):
        U0 = legacy.policy(torch.from_numpy(X)).numpy()
        out = {}
        for b, f in filters.items():
            U, infos = f(X, U0)
            out[b] = (U, infos)
            step[b].append(f.last_timing["total"])
            if b == "clarabel":
                parts["predict"].append(f.last_timing["predict"])
                parts["qp"].append(f.last_timing["qp"])
        (Ua, ia), (Ub, ib) = out["clarabel"], out["cvxpy"]
        for j in range(3):
            if not (ia[j].fallback or ib[j].fallback):
                max_diff = max(max_diff, float(np.abs(Ua[j] - Ub[j]).max()))
        X = world_step_np(world, X, Ua, 0.005)
    res = {
        "machine": machine(),
        "K": ctrl.K,
        "agents": 3,
        "steps": args.steps,
        "max_input_difference_between_paths_V": max_diff,
        "peak_rss_mb": peak_rss_mb(),
        **{b: stats(step[b]) for b in filters},
        "clarabel_parts": {k: stats(v) for k, v in parts.items()},
    }
    md = [
        f"Filter step, three quadrotors, K = {ctrl.K} (all agents together), {res['machine']['date']}, "
        f"{res['machine']['cpu']}",
        "",
        "| QP path | step median ms | step p99 ms |",
        "|---|---|---|",
    ]
    for b in filters:
        md.append(f"| {b} | {res[b]['median_ms']:.2f} | {res[b]['p99_ms']:.2f} |")
    md += [
        "",
        f"clarabel path: prediction + margins {res['clarabel_parts']['predict']['median_ms']:.2f} ms, "
        f"three QPs {res['clarabel_parts']['qp']['median_ms']:.2f} ms (medians); same input from both "
        f"paths: max |u_clarabel - u_cvxpy| = {max_diff:.1e} V; peak RSS {res['peak_rss_mb']:.0f} MB",
    ]
    write("filter_step_landing", res, "\n".join(md))


if __name__ == "__main__":
    main()
