"""Table I side by side: state + sensitivity over the backup horizon, per agent.

    python bench/table1.py [--checkpoint PATH] [--calls N]

Methods, on the same states, interleaved in one process: scipy RK45 on the augmented system [x; vec(Q)]
(the ode45 analogue, default tolerances), CasADi's fixed-step 'rk' integrator (as the authors used it) and
CASADI 'cvodes', and kcbf's Koopman predictor (the filter's numpy path and the batched torch path).
Accuracy: max position error over the horizon against the true sampled-data backup flow (the closed-form
simulator that generated the training data). Paper (MATLAB, Dubins): ode45 21.5, CasADi 1.1, Koopman 0.2 ms.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from common import controller, machine, peak_rss_mb, stats, timed, write
from integrators import casadi_dubins, casadi_outputs, rk45_dubins

from kcbf.backup.base import rollout

PAPER_MS = {"rk45": 21.5, "casadi_rk": 1.1, "koopman": 0.2}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=200)
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    s, K, Ts = ctrl.system, ctrl.K, ctrl.Ts
    rng = np.random.default_rng(0)
    states = np.c_[rng.uniform(-1, 1, 100), rng.uniform(-1, 1, 100), rng.uniform(0.0, 0.15, 100),
                   rng.uniform(0, 2 * np.pi, 100)]
    truth = rollout(s, ctrl.backup, torch.from_numpy(states), ctrl.ts, Ts, K + 1).numpy()[..., :2]

    methods = {"rk45": lambda x0: rk45_dubins(s, x0, K, Ts)[0]}
    try:
        rk = casadi_dubins(s, K, Ts, "rk")
        cv = casadi_dubins(s, K, Ts, "cvodes")
        methods["casadi_rk"] = lambda x0: casadi_outputs(rk, x0, K)[0]
        methods["casadi_cvodes"] = lambda x0: casadi_outputs(cv, x0, K)[0]
    except ImportError:
        print("casadi not installed (pip install casadi): skipping its rows")
    methods["koopman"] = lambda x0: ctrl.model.predict_np(x0[None])[0][0]
    methods["koopman_torch"] = lambda x0: ctrl.predict(torch.from_numpy(x0)[None])[0][0].numpy()

    err = {m: 0.0 for m in methods}
    for i, x0 in enumerate(states):
        for m, fn in methods.items():
            xs = fn(x0)
            err[m] = max(err[m], float(np.linalg.norm(xs[:, :2] - truth[i], axis=1).max()))
    times = {m: [] for m in methods}
    for c in range(args.calls):  # interleaved
        x0 = states[c % len(states)]
        for m, fn in methods.items():
            times[m].append(timed(lambda fn=fn, x0=x0: fn(x0)))
    res = {"machine": machine(), "system": "dubins", "K": K, "Ts": Ts, "methods": {}}
    for m in methods:
        res["methods"][m] = {**stats(times[m]), "max_position_error_m": err[m]}
    kmed = res["methods"]["koopman"]["median_ms"]
    for m in methods:
        res["methods"][m]["ratio_to_koopman"] = res["methods"][m]["median_ms"] / kmed
    batched = {}
    for B in (1, 10, 100, 1000):
        xb = torch.from_numpy(np.resize(states, (B, 4)).copy())
        xn = xb.numpy()
        t_t = [timed(lambda: ctrl.predict(xb)) for _ in range(30)]
        t_n = [timed(lambda: ctrl.model.predict_np(xn)) for _ in range(30)]
        batched[B] = {"torch_us_per_state": float(np.median(t_t) / B * 1e6),
                      "numpy_us_per_state": float(np.median(t_n) / B * 1e6)}
    res["batched"] = batched
    res["peak_rss_mb"] = peak_rss_mb()

    md = [f"Table I, Dubins car (K = {K} steps of {Ts} s), {res['machine']['date']}, {res['machine']['cpu']}, "
          f"torch {res['machine']['torch']} ({res['machine']['torch_threads']} threads)", "",
          "| method | median ms | mean ± std ms | ratio to Koopman | max position error vs true flow | paper (ms) |",
          "|---|---|---|---|---|---|"]
    for m, r in res["methods"].items():
        paper = PAPER_MS.get(m, "")
        md.append(f"| {m} | {r['median_ms']:.3f} | {r['mean_ms']:.3f} ± {r['std_ms']:.3f} | "
                  f"{r['ratio_to_koopman']:.1f}x | {r['max_position_error_m']:.2e} m | {paper} |")
    md += ["", "| batch | torch us/state | numpy us/state |", "|---|---|---|"]
    md += [f"| {B} | {v['torch_us_per_state']:.2f} | {v['numpy_us_per_state']:.2f} |" for B, v in batched.items()]
    md += ["", f"peak RSS {res['peak_rss_mb']:.0f} MB"]
    write("table1_dubins", res, "\n".join(md))


if __name__ == "__main__":
    main()
