"""Filter step benchmark: lift + predict + bound + rows + QP, single Dubins agent (K = 16), one obstacle.

    python bench/bench_filter.py [--checkpoint PATH] [--calls N] [--block B] [--episodes E]

1. QP paths on the same states: DAQP (the default), the hand-written active set, direct Clarabel (data
   updated in place) and cvxpy (DPP Parameters); the paths take turns in blocks of B calls (default 25):
   each block times what a control loop calling one filter sees, the turns spread the machine's drift.
   With the compiled kernels on (`kcbf._jit`), "daqp, numpy paths" is the default step with them off, in
   the same turns: what the kernels buy, measured in one process.
2. The parts of the default step, each timed on its own with the inputs of the same state, one state after
   the other (every part sees the caches a step leaves): input checks, g(x) and pi(x), the prediction
   (Q g), the certified region, the bound (its anchor search apart), the row assembly, the QP
   (and, where the nominal input misses a row, DAQP's own update + solve inside it), the certificate check.
3. The closed loop: whole obstacle episodes (experiment=dubins_obstacle), DAQP and active-set filters in
   alternating episodes; the filter's own step time (`FilterInfo.step_time`) of every control step.

States: the 100 control steps of the filtered obstacle scenario (the rows turn active as the car passes
the obstacle) and 500 uniform states of the data box short of the obstacle.
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from common import controller, machine, peak_rss_mb, stats, write  # noqa: E402

from kcbf import _jit  # noqa: E402
from kcbf.bounds import kernels as bound_kernels  # noqa: E402
from kcbf.safety.barriers import CircleObstacle  # noqa: E402
from kcbf.safety.certify import rows_met  # noqa: E402
from kcbf.safety.filter import RobustCBFFilter  # noqa: E402

BACKENDS = ("daqp", "active_set", "clarabel", "cvxpy")
OBSTACLES = [CircleObstacle(0.5, 0.0, 0.05)]


class NumpyPaths:
    """A filter called with the compiled kernels off (`kcbf._jit`): the numpy paths they replace, timed in
    the same turns as the default."""

    def __init__(self, f: RobustCBFFilter):
        self.f = f

    def __call__(self, x, u0):
        _jit.ENABLED = False
        try:
            return self.f(x, u0)
        finally:
            _jit.ENABLED = True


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
    return {
        "max_input_difference_to_clarabel": diff,
        "active_share": active / len(X),
        "fallback_share": fallback / len(X),
    }


PARTS = (
    "checks",
    "g and pi",
    "prediction (Q g)",
    "certified region",
    "bound: anchor search",
    "bound: the rest",
    "row assembly",
    "QP (set-up + solve)",
    "QP: DAQP update + solve",
    "certificate check",
    "whole step",
)


def time_alone(f: RobustCBFFilter, X: np.ndarray, U0: np.ndarray, calls: int) -> list[float]:
    """The default step called back to back, nothing else in between (a control loop calling only the
    filter, as fast as it can) -> [seconds] of `calls` calls cycling over the states."""
    pc, out = time.perf_counter, []
    for c in range(calls):
        x, u0 = X[c % len(X)], U0[c % len(X)]
        t = pc()
        f(x, u0)
        out.append(pc() - t)
    return out


def time_parts(f: RobustCBFFilter, X: np.ndarray, U0: np.ndarray, calls: int) -> dict:
    """The parts of the default (DAQP) step as the step calls them, each on the inputs of the same state,
    part after part -> {part: [seconds]} ("QP: DAQP update + solve" only where the nominal input misses a
    row). With the compiled kernels on, the prediction is `Controller.step_one`'s (`predict_directions_one`)
    and the bound `ErrorBound.evaluate_one` (its anchor search, on the speed line, timed apart and taken off);
    with them off, the numpy paths of `step_quantities`."""
    ctrl, pc = f.ctrl, time.perf_counter
    bound = ctrl.bound
    out = {p: [] for p in PARTS}
    jit = _jit.enabled()
    for c in range(calls):
        x, u0 = X[c % len(X)], U0[c % len(X)]
        t0 = pc()
        xn, u0 = f._inputs(x, u0)
        t1 = pc()
        g = ctrl.system.g_np(xn)
        u_b = ctrl.backup.pi_np(xn)[0]
        t2 = pc()
        if jit:
            xs, Qg, _ = ctrl.model.predict_directions_one(xn, np.ascontiguousarray(g[0]))
        else:
            xs, Qg = ctrl.model.predict_directions_np(xn, g)
            xs, Qg = xs[0], Qg[0]
        t3 = pc()
        region = ctrl.certified_region_np(xn)
        t4 = pc()
        line = bound._line
        if jit and line is not None:  # the compiled step's search, alone
            idx = np.empty(bound.n_candidates, dtype=np.int64)
            q = float(xn[0, bound.dcoords[0]] * bound._search_w[0])
            t4 = pc()
            bound_kernels.line_query(line._sorted, line._order, q, idx.shape[0], idx)
        else:
            t4 = pc()
            bound._candidates(xn)
        t5 = pc()
        if jit:
            e = bound.evaluate_one(xn[0], xs)[0]
        else:
            e = bound.evaluate_np(xn, xs[None], region)[0][0]
        t6 = pc()
        f.assemble(xn[0], xs, Qg, e, u_b)
        t7 = pc()
        res = f.qp.solve(f._G, f._b, u0)
        t8 = pc()
        rows_met(f._G, f._b, res.u, f.slack_tol)
        t9 = pc()
        f(x, u0)
        t10 = pc()
        for p, dt in zip(
            PARTS,
            (
                t1 - t0,
                t2 - t1,
                t3 - t2,
                t4 - t3,
                t5 - t4,
                t6 - t5 - (t5 - t4),
                t7 - t6,
                t8 - t7,
                None,
                t9 - t8,
                t10 - t9,
            ),
            strict=True,
        ):
            if dt is not None:
                out[p].append(dt)
        if f.qp.last_path == "daqp":
            t11 = pc()
            f.qp.daqp_raw(f._G, f._b, u0)
            out["QP: DAQP update + solve"].append(pc() - t11)
    return out


def closed_loop(ctrl, episodes: int) -> dict:
    """Step times of the filter inside whole obstacle episodes, DAQP and active set alternating."""
    from kcbf import pipeline
    from kcbf.config import load_config

    out = {b: [] for b in ("daqp", "active_set")}
    for _ in range(episodes):
        for b in out:
            cfg = load_config(
                ["progress=false", "logger=none", "experiment=dubins_obstacle", f"filter.backend={b}"]
            )
            roll = pipeline.episode(cfg, ctrl).rollout
            out[b] += roll.step_time[:, 0].tolist()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=500, help="timed calls per path and state set")
    ap.add_argument("--block", type=int, default=25, help="consecutive calls of one path per turn")
    ap.add_argument("--episodes", type=int, default=5, help="closed-loop episodes per backend")
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    filters = {b: RobustCBFFilter(ctrl, OBSTACLES, alpha=2.0, backend=b) for b in BACKENDS}
    if _jit.enabled():  # the default step without its compiled kernels, in the same turns
        filters["daqp, numpy paths"] = NumpyPaths(RobustCBFFilter(ctrl, OBSTACLES, alpha=2.0, backend="daqp"))
    rng = np.random.default_rng(0)
    sets = {
        "scenario": scenario_states(ctrl),
        "box": (
            np.c_[
                rng.uniform(-0.5, 0.3, 500),
                rng.uniform(-0.2, 0.2, 500),
                rng.uniform(0, 0.15, 500),
                rng.uniform(-0.5, 0.5, 500),
            ],
            np.tile([0.05, 0.0], (500, 1)),
        ),
    }
    for f in filters.values():  # warm up: imports, first solves
        for x, u0 in zip(*[a[:20] for a in sets["scenario"]], strict=True):
            f(x, u0)
    res = {
        "machine": machine(),
        "K": ctrl.K,
        "calls": args.calls,
        "block": args.block,
        "sets": {},
        "parts": {},
        "load_before": os.getloadavg(),
    }
    for name, (X, U0) in sets.items():
        times = time_paths(filters, X, U0, args.calls, args.block)
        r = agreement(filters, X, U0)
        for b in filters:
            r[b] = {"step": stats(times[b]["step"]), "qp_solve": stats(times[b]["qp"])}
        res["sets"][name] = r
        res.setdefault("alone", {})[name] = stats(time_alone(filters["daqp"], X, U0, args.calls))
        parts = time_parts(filters["daqp"], X, U0, args.calls)
        res["parts"][name] = {p: stats(v) if v else None for p, v in parts.items()}
    loop = closed_loop(ctrl, args.episodes)
    res["closed_loop"] = {b: stats(v) for b, v in loop.items()}
    res["load_after"] = os.getloadavg()
    res["peak_rss_mb"] = peak_rss_mb()

    md = [
        f"Filter step, Dubins single agent, K = {ctrl.K}, one obstacle, {res['machine']['date']}, "
        f"{res['machine']['cpu']}, load average {res['load_before'][0]:.1f} before / "
        f"{res['load_after'][0]:.1f} after (2 cores); paths in turns of {args.block} calls; compiled kernels "
        f"{'on' if _jit.enabled() else 'off (numba missing or KCBF_JIT=0)'}",
        "",
    ]
    for name, r in res["sets"].items():
        md += [
            f"**{name} states** ({len(sets[name][0])}; a row active in {100 * r['active_share']:.0f}%, "
            f"fallback in {100 * r['fallback_share']:.0f}%)",
            "",
            "| QP path | step median ms | step p99 ms | QP solve median ms | QP solve p99 ms |",
            "|---|---|---|---|---|",
        ]
        for b in filters:
            s, q = r[b]["step"], r[b]["qp_solve"]
            md.append(
                f"| {b} | {s['median_ms']:.3f} | {s['p99_ms']:.3f} | {q['median_ms']:.3f} | "
                f"{q['p99_ms']:.3f} |"
            )
        d = r["max_input_difference_to_clarabel"]
        md += [
            "",
            "same input as Clarabel's: "
            + ", ".join(f"max |u_{b} - u_clarabel| = {v:.1e}" for b, v in d.items()),
            "",
        ]
    md += [
        "The default (DAQP) step alone, call after call (nothing else in between; median / p99 us): "
        + ", ".join(f"{n} states {1e3 * a['median_ms']:.1f} / {1e3 * a['p99_ms']:.1f}"
                    for n, a in res["alone"].items()),
        "",
        "Parts of the default (DAQP) step, each timed alone on the same states (median / p99 us):",
        "",
        "| part | " + " | ".join(f"{n} states" for n in sets) + " |",
        "|---|" + "---|" * len(sets),
    ]
    for p in PARTS:
        cells = []
        for name in sets:
            st = res["parts"][name][p]
            cells.append(
                "—"
                if st is None
                else f"{1e3 * st['median_ms']:.1f} / {1e3 * st['p99_ms']:.1f}"
                + ("" if p != "QP: DAQP update + solve" else f" ({st['n']} calls)")
            )
        md.append(f"| {p} | " + " | ".join(cells) + " |")
    cl = res["closed_loop"]
    md += [
        "",
        f"Closed loop ({args.episodes} obstacle episodes per backend, alternating; the filter's step "
        f"time at every control step): DAQP median {1e3 * cl['daqp']['median_ms']:.1f} us, p99 "
        f"{1e3 * cl['daqp']['p99_ms']:.1f} us; active set median {1e3 * cl['active_set']['median_ms']:.1f}"
        f" us, p99 {1e3 * cl['active_set']['p99_ms']:.1f} us",
        "",
        f"peak RSS {res['peak_rss_mb']:.0f} MB",
    ]
    write("filter_step", res, "\n".join(md))


if __name__ == "__main__":
    main()
