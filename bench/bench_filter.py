"""Filter step benchmark: lift + predict + bound + QP, single Dubins agent (K = 16), through the three QP
paths on the same states: the exact active-set path (the default), the direct Clarabel path (data updated
in place) and the cvxpy Parameter (DPP) path.

    python bench/bench_filter.py [--checkpoint PATH] [--calls N] [--block B]

States: the 100 control steps of the filtered obstacle scenario (experiment=dubins_obstacle: the rows turn
active as the car passes the obstacle) and 500 uniform states of the data box short of the obstacle. The
paths take turns in blocks of B calls (default 25) on the same states: each block times what a control
loop calling one filter sees, and the turns spread any drift of the machine over all paths.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from common import controller, machine, peak_rss_mb, stats, write  # noqa: E402

from kcbf.safety.barriers import CircleObstacle  # noqa: E402
from kcbf.safety.filter import RobustCBFFilter  # noqa: E402

BACKENDS = ("active_set", "clarabel", "cvxpy")


def scenario_states(ctrl) -> tuple[np.ndarray, np.ndarray]:
    """(x (T, 4), u0 (T, 2)) along the filtered obstacle scenario of the README's demo."""
    from kcbf import pipeline
    from kcbf.config import load_config

    cfg = load_config(["progress=false", "logger=none", "experiment=dubins_obstacle"])
    roll = pipeline.episode(cfg, ctrl).rollout
    return roll.x[:-1, 0], roll.u_nominal[:, 0]


def time_paths(filters: dict, X: np.ndarray, U0: np.ndarray, calls: int, block: int) -> dict:
    """Each filter in turn on blocks of `block` consecutive states -> per path lists of step, QP times."""
    out = {b: {"step": [], "qp": []} for b in filters}
    i = 0
    while i < calls:
        idx = [(i + j) % len(X) for j in range(min(block, calls - i))]
        for b, f in filters.items():
            for t in idx:
                _, info = f(X[t], U0[t])
                out[b]["step"].append(info.step_time)
                if np.isfinite(info.solve_time):
                    out[b]["qp"].append(info.solve_time)
        i += len(idx)
    return out


def agreement(filters: dict, X: np.ndarray, U0: np.ndarray) -> dict:
    """Largest input difference of each path to Clarabel's where both certify; active and fallback shares."""
    diff = {b: 0.0 for b in filters if b != "clarabel"}
    active = fallback = 0
    for x, u0 in zip(X, U0, strict=True):
        ref, iref = filters["clarabel"](x, u0)
        active += iref.n_active > 0
        fallback += iref.fallback
        for b in diff:
            u, info = filters[b](x, u0)
            if not (info.fallback or iref.fallback):
                diff[b] = max(diff[b], float(np.abs(u - ref).max()))
    return {"max_input_difference_to_clarabel": diff, "active_share": active / len(X),
            "fallback_share": fallback / len(X)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=500, help="timed calls per path and state set")
    ap.add_argument("--block", type=int, default=25, help="consecutive calls of one path per turn")
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    obstacles = [CircleObstacle(0.5, 0.0, 0.05)]
    filters = {b: RobustCBFFilter(ctrl, obstacles, alpha=2.0, backend=b) for b in BACKENDS}
    rng = np.random.default_rng(0)
    sets = {
        "scenario": scenario_states(ctrl),
        "box": (np.c_[rng.uniform(-0.5, 0.3, 500), rng.uniform(-0.2, 0.2, 500), rng.uniform(0, 0.15, 500),
                      rng.uniform(-0.5, 0.5, 500)], np.tile([0.05, 0.0], (500, 1))),
    }
    for f in filters.values():  # warm up: imports, first solves
        for x, u0 in zip(*[a[:20] for a in sets["scenario"]], strict=True):
            f(x, u0)
    res = {"machine": machine(), "K": ctrl.K, "calls": args.calls, "block": args.block, "sets": {}}
    for name, (X, U0) in sets.items():
        times = time_paths(filters, X, U0, args.calls, args.block)
        r = agreement(filters, X, U0)
        for b in filters:
            r[b] = {"step": stats(times[b]["step"]), "qp_solve": stats(times[b]["qp"])}
        res["sets"][name] = r
    res["peak_rss_mb"] = peak_rss_mb()

    md = [f"Filter step, Dubins single agent, K = {ctrl.K}, one obstacle, {res['machine']['date']}, "
          f"{res['machine']['cpu']}; paths in turns of {args.block} calls", ""]
    for name, r in res["sets"].items():
        md += [f"**{name} states** ({len(sets[name][0])}; a row active in {100 * r['active_share']:.0f}%, "
               f"fallback in {100 * r['fallback_share']:.0f}%)", "",
               "| QP path | step median ms | step p99 ms | QP solve median ms | QP solve p99 ms |",
               "|---|---|---|---|---|"]
        for b in filters:
            s, q = r[b]["step"], r[b]["qp_solve"]
            md.append(f"| {b} | {s['median_ms']:.3f} | {s['p99_ms']:.3f} | {q['median_ms']:.3f} | "
                      f"{q['p99_ms']:.3f} |")
        d = r["max_input_difference_to_clarabel"]
        md += ["", "same input as Clarabel's: " + ", ".join(f"max |u_{b} - u_clarabel| = {v:.1e}"
                                                         for b, v in d.items()), ""]
    md += [f"peak RSS {res['peak_rss_mb']:.0f} MB"]
    write("filter_step", res, "\n".join(md))


if __name__ == "__main__":
    main()
