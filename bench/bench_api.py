"""The public API's latency for one Dubins state: `ctrl.predict` (the documented torch API), against the numpy
path the filter takes (`ctrl.model.predict_np`) and torch's own path (`ctrl.model.predict`), with the other
core idle and with it busy (a `python -c "while True: pass"` process started here), in the user's default
environment: torch's default intra-op threads and numpy's default BLAS threads (this script sets neither).

    python bench/bench_api.py [--checkpoint PATH] [--calls N] [--turn T]

The three calls take turns in blocks of T calls (default 20) on the same states; each call is timed on its
own (median and p99). Then the public call and the numpy path each on its own, N calls each in blocks of
500 consecutive calls taking turns (what a control loop calling only it sees: the tail without the other
paths' cache traffic in between; the blocks spread the machine's drift over both). Then the bound of
one state, `ctrl.error_bound` against the filter's compiled step `ctrl.step_one`, in turns. Then batches:
ctrl.predict against predict_np per state, B = 1 ... 1000.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np
import torch
from common import controller, machine, write

ALONE_BLOCK = 500  # consecutive calls of one path in the "alone" runs (a control loop calling only it)


def turns(fns: dict, states: np.ndarray, calls: int, turn: int) -> dict:
    """{name: [seconds]}: every function in turn on blocks of `turn` consecutive states (called with the
    state's index)."""
    out = {k: [] for k in fns}
    pc, c = time.perf_counter, 0
    while c < calls:
        block = [(c + j) % len(states) for j in range(min(turn, calls - c))]
        for k, fn in fns.items():
            for x in block:
                t = pc()
                fn(x)
                out[k].append(pc() - t)
        c += len(block)
    return out


def summary(v) -> dict:
    a = np.asarray(v) * 1e6
    return {
        "median_us": float(np.median(a)),
        "p90_us": float(np.percentile(a, 90)),
        "p99_us": float(np.percentile(a, 99)),
        "n": int(a.size),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=4000)
    ap.add_argument("--turn", type=int, default=20)
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    rng = np.random.default_rng(0)
    states = np.c_[
        rng.uniform(-1, 1, 200),
        rng.uniform(-1, 1, 200),
        rng.uniform(0.0, 0.15, 200),
        rng.uniform(-np.pi, np.pi, 200),
    ]
    tensors = [torch.from_numpy(x[None].copy()) for x in states]
    arrays = [x[None].copy() for x in states]

    def api(i):
        return ctrl.predict(tensors[i])

    def numpy_path(i):
        return ctrl.model.predict_np(arrays[i])

    def torch_path(i):
        with torch.no_grad():
            return ctrl.model.predict(tensors[i])

    fns = {"ctrl.predict": api, "model.predict_np": numpy_path, "torch model.predict": torch_path}
    for fn in fns.values():  # warm up
        for i in range(50):
            fn(i)
    res = {
        "machine": machine(),
        "calls": args.calls,
        "turn": args.turn,
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "runs": {},
    }
    for load in ("idle", "busy"):
        hog = None
        if load == "busy":
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(0.5)
        try:
            t = turns(fns, states, args.calls, args.turn)
            # each path on its own, call after call: a control loop calling only it (its own tail), in
            # blocks of ALONE_BLOCK calls taking turns: the machine's drift (docs/benchmarks.md) hits both
            alone = turns({k: fns[k] for k in ("ctrl.predict", "model.predict_np")}, states, args.calls,
                          min(ALONE_BLOCK, args.calls))
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        res["runs"][load] = {k: summary(v) for k, v in t.items()}
        res["runs"][load]["load_average"] = os.getloadavg()[0]
        res["alone"] = {**res.get("alone", {}), load: {k: summary(v) for k, v in alone.items()}}
    # the bound: ctrl.error_bound (torch in, torch out) against the filter's own compiled step (numpy)
    g = [np.ascontiguousarray(ctrl.system.g_np(a)[0]) for a in arrays]
    bound_fns = {"ctrl.error_bound": lambda i: ctrl.error_bound(tensors[i]),
                 "ctrl.step_one": lambda i: ctrl.step_one(arrays[i][0], g[i])}
    for fn in bound_fns.values():
        for i in range(50):
            fn(i)
    res["bound"] = {k: summary(v) for k, v in turns(bound_fns, states, args.calls // 2, args.turn).items()}
    batched = {}
    for B in (1, 10, 32, 33, 100, 1000):
        x = np.resize(states, (B, 4))
        xt = torch.from_numpy(x.copy())
        reps = 200 if B <= 100 else 30
        pair = {"api": lambda _, xt=xt: ctrl.predict(xt), "numpy": lambda _, x=x: ctrl.model.predict_np(x)}
        tt = turns(pair, states, reps, 10)
        batched[B] = {k: float(np.median(v)) / B * 1e6 for k, v in tt.items()}
    res["batched_us_per_state"] = batched

    md = [
        f"Public API, one Dubins state, {res['machine']['date']}, {res['machine']['cpu']}, torch "
        f"{res['machine']['torch']} with its default {res['torch_threads']} intra-op threads "
        f"(OMP_NUM_THREADS {res['omp_num_threads'] or 'unset'}); calls in turns of {args.turn}",
        "",
        "| other core | call | median us | p90 us | p99 us | p99 / median | median / numpy path |",
        "|---|---|---|---|---|---|---|",
    ]
    for load, r in res["runs"].items():
        base = r["model.predict_np"]["median_us"]
        for k in fns:
            s = r[k]
            md.append(
                f"| {load} (load {r['load_average']:.1f}) | {k} | {s['median_us']:.1f} | "
                f"{s['p90_us']:.1f} | {s['p99_us']:.1f} | {s['p99_us'] / s['median_us']:.1f} | "
                f"{s['median_us'] / base:.2f} |"
            )
    md += ["", "Each path on its own, call after call (a loop calling only it):", "",
           "| other core | call | median us | p90 us | p99 us | p99 / median | median / numpy path |",
           "|---|---|---|---|---|---|---|"]
    for load, r in res["alone"].items():
        base = r["model.predict_np"]["median_us"]
        for k, s in r.items():
            md.append(f"| {load} | {k} | {s['median_us']:.1f} | {s['p90_us']:.1f} | {s['p99_us']:.1f} | "
                      f"{s['p99_us'] / s['median_us']:.1f} | {s['median_us'] / base:.2f} |")
    eb, so = res["bound"]["ctrl.error_bound"], res["bound"]["ctrl.step_one"]
    md += ["", "The bound of one state, in turns (other core idle): ctrl.error_bound "
           f"{eb['median_us']:.1f} us median (p99 {eb['p99_us']:.1f}), the filter's step_one (numpy in, "
           f"numpy out, Q g as well) {so['median_us']:.1f} us: {eb['median_us'] / so['median_us']:.2f}x"]
    md += ["", "| batch | ctrl.predict us/state | predict_np us/state |", "|---|---|---|"]
    md += [f"| {B} | {v['api']:.2f} | {v['numpy']:.2f} |" for B, v in batched.items()]
    write("public_api", res, "\n".join(md))


if __name__ == "__main__":
    main()
