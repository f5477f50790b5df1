"""Benchmark: Koopman prediction (state + sensitivity over the backup horizon) against forward integration
with scipy's RK45 on the augmented system [x; vec(Q)], and the full filter step. Figures, not tests.

    python bench/bench_filter.py [--checkpoint PATH] [--calls N] [--json OUT]

Trains a Dubins controller in a temporary folder when no checkpoint is given. All methods run on the same
states, interleaved, in one process. Accuracy: max position error over the horizon against the true
(sampled-data) backup flow, and RK45's own integration error against a tight (1e-12) RK45 run.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.integrate import solve_ivp

from kcbf import load_controller, pipeline
from kcbf.backup.base import rollout
from kcbf.config import load_config
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter


def dubins_augmented_rhs(v_max: float, a_max: float, r_max: float):
    """Continuous-time backup closed loop of the Dubins car with its sensitivity, for solve_ivp:
    d/dt [x; vec(Q)] = [f_pi(x); grad f_pi(x) Q] (the ode45 set-up of Table I), in numpy."""
    w = r_max / v_max

    def rhs(t, s):
        X, Y, v, th = s[:4]
        Q = s[4:].reshape(4, 4)
        c, sn, sg = np.cos(th), np.sin(th), np.sign(v)
        f = np.array([v * c, v * sn, -a_max * sg, abs(v) * w])
        J = np.array([[0, 0, c, -v * sn], [0, 0, sn, v * c], [0, 0, 0, 0], [0, 0, sg * w, 0]])
        return np.concatenate([f, (J @ Q).ravel()])

    return rhs


def rk45(ctrl, x0: np.ndarray, rtol: float = 1e-3, atol: float = 1e-6):
    """State and sensitivity at t_k = k Ts, k = 0..K (scipy RK45; default tolerances unless given).

    The braking flow stops at v = 0 (S0); integrating sign(v) through zero would chatter, so the stop is a
    terminal event after which the state is constant and the speed row of Q is zero (v stays 0 whatever v0).
    """
    s = ctrl.system
    rhs = dubins_augmented_rhs(s.v_max, s.a_max, s.r_max)
    t_eval = np.arange(ctrl.K + 1) * ctrl.Ts
    s0 = np.concatenate([x0, np.eye(4).ravel()])
    out = np.empty((ctrl.K + 1, 20))
    if x0[2] == 0.0:
        out[:] = s0
        out[:, 8:12] = 0.0
        return out[:, :4], out[:, 4:].reshape(-1, 4, 4)

    def stop(t, y):
        return y[2]

    stop.terminal = True
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), s0, method="RK45", t_eval=t_eval, rtol=rtol, atol=atol, events=stop)
    m = sol.y.shape[1]
    out[:m] = sol.y.T
    if m <= ctrl.K:
        last = sol.y_events[0][0] if sol.y_events[0].size else sol.y[:, -1]
        last = last.copy()
        last[2] = 0.0
        last[8:12] = 0.0
        out[m:] = last
    return out[:, :4], out[:, 4:].reshape(-1, 4, 4)


def timeit(fn, calls: int) -> list[float]:
    out = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def summary(ts: list[float]) -> dict:
    a = np.array(ts) * 1e3
    return {"median_ms": float(np.median(a)), "mean_ms": float(a.mean()), "std_ms": float(a.std()),
            "p99_ms": float(np.percentile(a, 99))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--rk45-calls", type=int, default=100)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.checkpoint is None:
        tmp = Path(tempfile.mkdtemp())
        pipeline.train(load_config(["progress=false", "logger=none"]), tmp)
        args.checkpoint = str(tmp / "controller.pt")
    ctrl = load_controller(args.checkpoint)
    rng = np.random.default_rng(0)
    states = np.c_[rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64), rng.uniform(0.03, 0.15, 64),
                   rng.uniform(0, 2 * np.pi, 64)]
    res: dict = {"machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
                 "date": time.strftime("%Y-%m-%d"), "K": ctrl.K}

    # accuracy against a tight reference integration
    # The true backup flow is the sampled-data one (pi held over ts = 0.02 s), which the simulator computes in
    # closed form; RK45 integrates the continuous-time f_pi as the authors' ode45 did.
    truth = rollout(ctrl.system, ctrl.backup, torch.from_numpy(states), ctrl.ts, ctrl.Ts, ctrl.K + 1).numpy()
    errs = {"koopman_vs_true": [], "rk45_vs_true": [], "rk45_vs_tight_continuous": []}
    for i, x0 in enumerate(states):
        tight, _ = rk45(ctrl, x0, 1e-12, 1e-12)
        rk, _ = rk45(ctrl, x0)
        xs, _ = ctrl.model.predict_np(x0[None])
        errs["koopman_vs_true"].append(np.linalg.norm(xs[0, :, :2] - truth[i, :, :2], axis=1).max())
        errs["rk45_vs_true"].append(np.linalg.norm(rk[:, :2] - truth[i, :, :2], axis=1).max())
        errs["rk45_vs_tight_continuous"].append(np.linalg.norm(rk[:, :2] - tight[:, :2], axis=1).max())
    res["max_position_error_m"] = {k: float(max(v)) for k, v in errs.items()}

    # interleaved timing
    k_single, k_torch, rk = [], [], []
    for i in range(args.calls):
        x0 = states[i % len(states)]
        k_single += timeit(lambda x0=x0: ctrl.model.predict_np(x0[None]), 1)
        xt = torch.from_numpy(x0)[None]
        k_torch += timeit(lambda xt=xt: ctrl.predict(xt), 1)
        if i < args.rk45_calls:
            rk += timeit(lambda x0=x0: rk45(ctrl, x0), 1)
    res["predict_single_numpy"] = summary(k_single)
    res["predict_single_torch"] = summary(k_torch)
    res["rk45_augmented"] = summary(rk)
    for B in (10, 100, 1000):
        xb = torch.from_numpy(np.resize(states, (B, 4)).copy())
        t = timeit(lambda xb=xb: ctrl.predict(xb), 30)
        res[f"predict_batch_{B}"] = {**summary(t), "us_per_state": float(np.median(t) / B * 1e6)}
    res["ratio_rk45_over_koopman"] = res["rk45_augmented"]["median_ms"] / res["predict_single_numpy"]["median_ms"]

    # filter step
    f = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0.0, 0.05)], alpha=2.0)
    u0 = np.array([0.05, 0.0])
    xs_f = np.c_[rng.uniform(-0.5, 0.2, 500), rng.uniform(-0.2, 0.2, 500), rng.uniform(0, 0.15, 500),
                 rng.uniform(-0.5, 0.5, 500)]
    for x in xs_f[:20]:
        f(x, u0)
    step, solve = [], []
    for i in range(args.calls):
        _, info = f(xs_f[i % 500], u0)
        step.append(info.step_time)
        if np.isfinite(info.solve_time):
            solve.append(info.solve_time)
    res["filter_step"] = summary(step)
    res["qp_solve"] = summary(solve)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    print(f"kcbf benchmark ({res['machine']}, {res['date']}), Dubins, K = {ctrl.K}")
    print("| what | median ms | mean ms | p99 ms |")
    print("|---|---|---|---|")
    for key in ("predict_single_numpy", "predict_single_torch", "rk45_augmented", "predict_batch_10",
                "predict_batch_100", "predict_batch_1000", "filter_step", "qp_solve"):
        s = res[key]
        print(f"| {key} | {s['median_ms']:.4f} | {s['mean_ms']:.4f} | {s['p99_ms']:.4f} |")
    print(f"batched 1000: {res['predict_batch_1000']['us_per_state']:.2f} us per state")
    print(f"RK45 / Koopman (single state): {res['ratio_rk45_over_koopman']:.0f}x")
    print(f"max position error vs tight reference: {res['max_position_error_m']}")
    print(f"peak RSS: {res['peak_rss_mb']:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
