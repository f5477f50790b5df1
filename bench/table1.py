"""Table I side by side: state + sensitivity over the backup horizon, per agent.

    python bench/table1.py [--system {dubins,quadrotor,all}] [--checkpoint PATH ...] [--calls N]
                           [--quad-calls N] [--turn T]

Methods, on the same states, interleaved in one process: scipy RK45 on the augmented system [x; vec(Q)]
(the ode45 analogue, default tolerances), CasADi's fixed-step 'rk' integrator (as the authors used it) and
CASADI 'cvodes', and kcbf's Koopman predictor (the filter's numpy path and the batched torch path).
Timed twice: call by call (each call after one call of every other method, with the caches they left) and
in turns of T consecutive calls per method (default 10: what a control loop calling one method sees).

Dubins: accuracy is the max position error over the horizon against the true sampled-data backup flow (the
closed-form simulator that generated the training data). Paper (MATLAB, Dubins): ode45 21.5, CasADi 1.1,
Koopman 0.2 ms.

Quadrotor (16 states, HoverPD backup, K = 100 steps of Ts = 0.01 s): the integrators integrate the
continuous nominal closed loop (bench/integrators.py); truth is DOP853 at rtol 1e-10, atol 1e-12 of the
same loop. The Koopman model learned the zero-order-hold sampled flow (pi held over 1 ms, kcbf.backup.base
.rollout, the data generator), so every method's error is reported against both: the continuous truth and
that ZOH flow. Paper: ode45 28.0 +- 1.5, CasADi 4.5 +- 0.2, Koopman 0.2 +- 0.1 ms (mean +- std).
"""

from __future__ import annotations

import argparse
import os

# Per-agent timings are single-core: one BLAS / OpenMP / torch thread unless the environment says otherwise
# (set before numpy and torch load). With two threads each on a 2-core machine shared with other work, the
# single-state quadrotor predict_np median rose from ~0.5 to ~7.5 ms (torch's and OpenBLAS's worker threads
# contending for the cores).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import controller, machine, peak_rss_mb, stats, timed, write  # noqa: E402
from integrators import (  # noqa: E402
    casadi_dubins,
    casadi_dubins_zoh,
    casadi_outputs,
    casadi_quadrotor,
    quadrotor_flow,
    quadrotor_rhs,
    rk45_dubins,
    rk45_dubins_zoh,
    rk45_quadrotor,
)

from kcbf.backup.base import rollout  # noqa: E402

PAPER_MS = {"rk45": 21.5, "casadi_rk": 1.1, "koopman": 0.2}
# the paper's quadrotor row, mean and std (ms)
PAPER_QUAD_MS = {"rk45": (28.0, 1.5), "casadi_rk": (4.5, 0.2), "koopman": (0.2, 0.1)}
QUAD_OVERRIDES = [
    "progress=false",
    "logger=none",
    "system=quadrotor",
    "backup=hover_pd",
    "data=quadrotor_box",
    "dictionary=quadrotor47",
    "horizon=100",
    "bound.symmetry=translation_xy",
]


def interleaved(methods: dict, states: np.ndarray, calls: int, turn: int) -> tuple[dict, dict]:
    """Time every method on the same states in two ways, alternating block by block so that both see the same
    drift of the machine: call by call (each call after one call of every other method, with the caches they
    left) and in turns of `turn` consecutive calls per method. -> ({method: [seconds]}, same in turns)."""
    single = {m: [] for m in methods}
    turns = {m: [] for m in methods}
    c = 0
    while c < calls:
        batch = [states[(c + j) % len(states)] for j in range(min(turn, calls - c))]
        for x0 in batch:
            for m, fn in methods.items():
                single[m].append(timed(lambda fn=fn, x0=x0: fn(x0)))
        for m, fn in methods.items():
            for x0 in batch:
                turns[m].append(timed(lambda fn=fn, x0=x0: fn(x0)))
        c += len(batch)
    return single, turns


def sweep(candidates: dict, states: np.ndarray, error, probe: int = 10) -> dict:
    """Accuracy and a quick time of every candidate setting: candidates {name: (family, setting, fn)},
    error(fn) -> max position error over the states, probe calls (median) -> {name: {...}}."""
    out = {}
    for name, (family, setting, fn) in candidates.items():
        err = error(fn)
        fn(states[0])
        t = [timed(lambda fn=fn, x0=x0: fn(x0)) for x0 in states[:probe]]
        out[name] = {
            "family": family,
            "setting": setting,
            "max_position_error_m": err,
            "probe_median_ms": float(np.median(t)) * 1e3,
        }
    return out


def choose(sw: dict, target: float) -> dict:
    """Per family the cheapest setting (probe time) whose error is within `target`; where none is, the most
    accurate one, flagged. -> {family: name}."""
    best = {}
    for name, r in sw.items():
        f = r["family"]
        ok = r["max_position_error_m"] <= target
        key = (not ok, r["probe_median_ms"] if ok else r["max_position_error_m"])
        if f not in best or key < best[f][0]:
            best[f] = (key, name)
    return {f: name for f, (_, name) in best.items()}


def run_dubins(args, checkpoint: str | None):
    ctrl = controller(checkpoint)
    s, K, Ts, ts, backup = ctrl.system, ctrl.K, ctrl.Ts, ctrl.ts, ctrl.backup
    rng = np.random.default_rng(0)
    states = np.c_[
        rng.uniform(-1, 1, 100),
        rng.uniform(-1, 1, 100),
        rng.uniform(0.0, 0.15, 100),
        rng.uniform(0, 2 * np.pi, 100),
    ]
    truth = rollout(s, backup, torch.from_numpy(states), ts, Ts, K + 1).numpy()[..., :2]

    def error(fn) -> float:
        return max(
            float(np.linalg.norm(fn(x0)[:, :2] - truth[i], axis=1).max()) for i, x0 in enumerate(states)
        )

    koopman = {
        "koopman": lambda x0: ctrl.model.predict_np(x0[None])[0][0],
        "koopman ctrl.predict": lambda x0: ctrl.predict(torch.from_numpy(x0)[None])[0][0].numpy(),
        "koopman torch path": lambda x0: _torch_predict(ctrl.model, x0),
    }
    k_err = error(koopman["koopman"])
    # every integrator family over its settings, as `sweep` candidates (name -> family, setting, fn)
    cands = {}
    for rtol in (1e-2, 1e-3, 1e-5, 1e-7):
        cands[f"rk45 rtol {rtol:g}"] = (
            "scipy RK45, continuous loop, event stop at v = 0",
            f"rtol {rtol:g}, atol {rtol * 1e-3:g}",
            lambda x0, r=rtol: rk45_dubins(s, x0, K, Ts, rtol=r, atol=r * 1e-3)[0],
        )
    for rtol in (1e-3, 1e-6):
        cands[f"rk45 zoh rtol {rtol:g}"] = (
            "scipy RK45, sampled-data loop (pi held over ts)",
            f"rtol {rtol:g}, atol {rtol * 1e-3:g}",
            lambda x0, r=rtol: rk45_dubins_zoh(s, backup, x0, K, Ts, ts, rtol=r, atol=r * 1e-3)[0],
        )
    try:
        for n in (1, 2, 4, 8):
            fn = casadi_dubins(s, K, Ts, "rk", steps_per_sample=n)
            cands[f"casadi_rk {n}/Ts"] = (
                "CasADi 'rk' (RK4), continuous loop, sign(v)",
                f"{n} steps per Ts",
                lambda x0, fn=fn: casadi_outputs(fn, x0, K)[0],
            )
        for width in (1e-2, 1e-3, 1e-4, 1e-6):
            for tol, opts, said in (
                ("default", {}, "reltol 1e-6 abstol 1e-8"),
                ("loose", {"reltol": 1e-4, "abstol": 1e-7}, "reltol 1e-4 abstol 1e-7"),
            ):
                fn = casadi_dubins(s, K, Ts, "cvodes", smoothing=width, opts=opts)
                cands[f"casadi_cvodes w {width:g} {tol}"] = (
                    "CasADi 'cvodes' (BDF), continuous loop, sign(v) ~ tanh(v / w)",
                    f"w {width:g} m/s, {said}",
                    lambda x0, fn=fn: casadi_outputs(fn, x0, K)[0],
                )
        for n in (1, 2):
            fn = casadi_dubins_zoh(s, backup, K, Ts, ts, steps_per_hold=n)
            cands[f"casadi_rk4 zoh {n}/ts"] = (
                "CasADi SX RK4, sampled-data loop (pi held over ts, stop rule)",
                f"{n} step(s) per ts = {ts:g} s",
                lambda x0, fn=fn: casadi_outputs(fn, x0, K)[0],
            )
    except ImportError:
        print("casadi not installed (pip install casadi): skipping its rows")
    sw = sweep(cands, states, error)
    chosen = choose(sw, k_err)
    methods = {**{chosen[f]: cands[chosen[f]][2] for f in chosen}, **koopman}
    times, warm = interleaved(methods, states, args.calls, args.turn)
    res = {
        "machine": machine(),
        "system": "dubins",
        "K": K,
        "Ts": Ts,
        "turn": args.turn,
        "koopman_max_position_error_m": k_err,
        "sweep": sw,
        "chosen": chosen,
        "methods": {},
        "load_average": os.getloadavg(),
    }
    for m in methods:
        e = sw[m]["max_position_error_m"] if m in sw else k_err
        res["methods"][m] = {**stats(times[m]), "max_position_error_m": e, "in_turns": stats(warm[m])}
    kmed = res["methods"]["koopman"]["median_ms"]
    kwarm = res["methods"]["koopman"]["in_turns"]["median_ms"]
    for m in methods:
        r = res["methods"][m]
        r["ratio_to_koopman"] = r["median_ms"] / kmed
        r["in_turns"]["ratio_to_koopman"] = r["in_turns"]["median_ms"] / kwarm
    res["fastest_comparable"] = _fastest(res["methods"], chosen.values(), k_err)
    res["fastest_within_2x"] = _fastest(res["methods"], chosen.values(), 2 * k_err)
    batched = {}
    for B in (1, 10, 32, 100, 1000):
        xb = torch.from_numpy(np.resize(states, (B, 4)).copy())
        xn = xb.numpy()
        reps = 30 if B < 1000 else 20
        t_a = [timed(lambda xb=xb: ctrl.predict(xb)) for _ in range(reps)]
        t_n = [timed(lambda xn=xn: ctrl.model.predict_np(xn)) for _ in range(reps)]
        t_t = [timed(lambda xb=xb: _torch_predict(ctrl.model, xb)) for _ in range(reps)]
        batched[B] = {
            "api_us_per_state": float(np.median(t_a) / B * 1e6),
            "torch_us_per_state": float(np.median(t_t) / B * 1e6),
            "numpy_us_per_state": float(np.median(t_n) / B * 1e6),
        }
    res["batched"] = batched
    res["peak_rss_mb"] = peak_rss_mb()

    md = [
        f"Table I, Dubins car (K = {K} steps of {Ts} s), {res['machine']['date']}, {res['machine']['cpu']}, "
        f"torch {res['machine']['torch']} ({res['machine']['torch_threads']} threads), load average "
        f"{res['load_average'][0]:.1f}. Accuracy: max position error over 100 states against the true "
        f"sampled-data backup flow (pi held over {ts:g} s, the loop the model learned); Koopman: "
        f"{k_err * 1e3:.2f} mm.",
        "",
        "Settings swept (probe: median of 10 calls); per family the cheapest setting that reaches the "
        "Koopman model's accuracy, else its most accurate one:",
        "",
        "| family | setting | max position error | probe ms | reaches Koopman's accuracy |",
        "|---|---|---|---|---|",
    ]
    for name, r in sw.items():
        mark = " (chosen)" if name in chosen.values() else ""
        md.append(
            f"| {r['family']} | {r['setting']}{mark} | {r['max_position_error_m'] * 1e3:.3g} mm | "
            f"{r['probe_median_ms']:.3f} | {'yes' if r['max_position_error_m'] <= k_err else 'no'} |"
        )
    md += [
        "",
        f"| method | median ms, call by call | mean ± std ms | ratio to Koopman | median ms, turns of "
        f"{args.turn} | ratio | max position error vs true flow | paper (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, r in res["methods"].items():
        paper = PAPER_MS.get(m.split(" ")[0], "") if m.split(" ")[0] in ("rk45", "koopman") else ""
        w = r["in_turns"]
        md.append(
            f"| {m} | {r['median_ms']:.3f} | {r['mean_ms']:.3f} ± {r['std_ms']:.3f} | "
            f"{r['ratio_to_koopman']:.1f}x | {w['median_ms']:.3f} | {w['ratio_to_koopman']:.1f}x | "
            f"{r['max_position_error_m'] * 1e3:.3g} mm | {paper} |"
        )
    for key, what in (
        ("fastest_comparable", "at least as accurate as the Koopman model"),
        ("fastest_within_2x", "within 2x of its error"),
    ):
        f = res[key]
        md.append(
            ""
            if f is None
            else f"\nFastest baseline {what}: {f['name']} ({f['error_m'] * 1e3:.3g} mm): Koopman is "
            f"{f['ratio']:.1f}x faster call by call, {f['ratio_in_turns']:.1f}x in turns."
        )
    md += [
        "",
        "| batch | ctrl.predict us/state | numpy predict_np us/state | torch path us/state |",
        "|---|---|---|---|",
    ]
    md += [
        f"| {B} | {v['api_us_per_state']:.2f} | {v['numpy_us_per_state']:.2f} | "
        f"{v['torch_us_per_state']:.2f} |"
        for B, v in batched.items()
    ]
    md += ["", f"peak RSS {res['peak_rss_mb']:.0f} MB"]
    write("table1_dubins", res, "\n".join(md))


def _torch_predict(model, x):
    """The torch path of a model, numpy in: x (n,) -> xs (K+1, n); (B, n) -> the model's outputs."""
    with torch.no_grad():
        if isinstance(x, torch.Tensor):
            return model.predict(x)
        return model.predict(torch.from_numpy(x)[None])[0][0].numpy()


def _fastest(methods: dict, names, max_error: float) -> dict | None:
    """The fastest of the timed `names` (median in turns) with an error <= max_error, and Koopman's ratios."""
    ok = [m for m in names if methods[m]["max_position_error_m"] <= max_error]
    if not ok:
        return None
    m = min(ok, key=lambda m: methods[m]["in_turns"]["median_ms"])
    r = methods[m]
    return {
        "name": m,
        "error_m": r["max_position_error_m"],
        "ratio": r["ratio_to_koopman"],
        "ratio_in_turns": r["in_turns"]["ratio_to_koopman"],
    }


# ---- quadrotor ------------------------------------------------------------------------------------------
def quadrotor_model(checkpoint: str | None):
    """The Koopman model to time and its world: (system, backup, model, K, Ts, ts, data box lo, hi (16,),
    description). Without a checkpoint: EDMD (kcbf.pipeline.fit_model, the paper's 47 functions) on 250
    fresh backup trajectories from kcbf/conf/data/quadrotor_box.yaml (seed 0, ~3 s; refit every run, so no
    cache
    can go stale)."""
    from kcbf import load_controller, pipeline
    from kcbf.config import load_config

    cfg = load_config(QUAD_OVERRIDES)
    lo, hi = np.asarray(cfg.data.omega_lo, dtype=np.float64), np.asarray(cfg.data.omega_hi, dtype=np.float64)
    if checkpoint is not None:
        c = load_controller(checkpoint, system="quadrotor")
        return c.system, c.backup, c.model, c.K, c.Ts, c.ts, lo, hi, f"checkpoint {checkpoint}"
    system, backup = pipeline.make_world(cfg)
    data = pipeline.get_data(cfg, system, backup)
    model = pipeline.fit_model(cfg, system, data, backup)
    desc = (
        f"EDMD fit (kcbf.pipeline.fit_model), {type(model.dictionary).__name__} {model.dictionary.D} "
        f"functions, {data.n_trajectories} trajectories of kcbf/conf/data/quadrotor_box.yaml, seed {cfg.seed}"
    )
    return system, backup, model, int(cfg.horizon), float(cfg.data.Ts), float(cfg.data.ts), lo, hi, desc


def _pos_err(xs: np.ndarray, ref: np.ndarray) -> float:
    """max_k ||p_k - p_ref_k||: xs, ref (N, 16) -> float (m)."""
    return float(np.linalg.norm(xs[:, :3] - ref[:, :3], axis=1).max())


def _sens_err(Q: np.ndarray, ref: np.ndarray) -> float:
    """Relative sensitivity error of the position rows: max_k ||Q_k[:3] - R_k[:3]||_F / max_k ||R_k[:3]||_F.
    Q, ref (N, 16, 16)."""
    return float(
        np.linalg.norm(Q[:, :3] - ref[:, :3], axis=(1, 2)).max()
        / np.linalg.norm(ref[:, :3], axis=(1, 2)).max()
    )


def _zoh_sensitivity(system, backup, x0: np.ndarray, ts: float, Ts: float, K: int) -> np.ndarray:
    """dPhi/dx0 of the sampled zero-order-hold flow (kcbf.backup.base.rollout) by central differences,
    all 2 n perturbations in one batched rollout: x0 (B, 16) -> (B, K+1, 16, 16). Step 1e-6 (1 + |x_j|)."""
    B, n = x0.shape
    h = 1e-6 * (1 + np.abs(x0))  # (B, n)
    E = np.einsum("bj,jk->bjk", h, np.eye(n))  # (B, n, n): row j = h_j e_j
    xp = np.concatenate([(x0[:, None] + E), (x0[:, None] - E)], axis=1).reshape(-1, n)
    out = rollout(system, backup, torch.from_numpy(xp), ts, Ts, K + 1).numpy().reshape(B, 2, n, K + 1, n)
    # (B, n_in, K+1, n_out) -> (B, K+1, n_out, n_in)
    return ((out[:, 0] - out[:, 1]) / (2 * h[:, :, None, None])).transpose(0, 2, 3, 1)


def run_quadrotor(args, checkpoint: str | None):
    import time

    t_start = time.perf_counter()
    system, backup, model, K, Ts, ts, lo, hi, desc = quadrotor_model(checkpoint)
    t_fit = time.perf_counter() - t_start
    rng = np.random.default_rng(0)
    states = lo + (hi - lo) * rng.random((100, 16))
    full = np.arange(K + 1)
    t0 = time.perf_counter()
    truth = np.stack([quadrotor_flow(system, backup, x, K, Ts) for x in states])  # (100, K+1, 16)
    zoh = rollout(system, backup, torch.from_numpy(states), ts, Ts, K + 1).numpy()
    t_truth = time.perf_counter() - t0

    rk20 = casadi_quadrotor(system, backup, K, Ts, "rk")  # the authors' 20 RK4 steps over the horizon
    rkK = casadi_quadrotor(system, backup, K, Ts, "rk", steps=K)  # one RK4 step per sample
    cv = casadi_quadrotor(system, backup, K, Ts, "cvodes")
    rk50 = casadi_quadrotor(system, backup, K, Ts, "rk", steps=K // 2)
    cv2 = casadi_quadrotor(system, backup, K, Ts, "cvodes", opts={"reltol": 1e-2, "abstol": 1e-4})
    cv4 = casadi_quadrotor(system, backup, K, Ts, "cvodes", opts={"reltol": 1e-4, "abstol": 1e-6})

    def koop_torch(x0):
        with torch.no_grad():
            xs, Q = model.predict(torch.from_numpy(x0)[None])
        return xs[0].numpy(), Q[0].numpy()

    def koop_np(x0):
        xs, Q = model.predict_np(x0[None])
        return xs[0], Q[0]

    # name -> (x0 (16,) -> (xs (N+1, 16), Q (N+1, 16, 16)), sample indices of the outputs, description)
    methods = {
        "rk45": (
            lambda x0: rk45_quadrotor(system, backup, x0, K, Ts),
            full,
            "scipy RK45, rtol 1e-3 atol 1e-6, CasADi-generated [f; grad f Q]",
        ),
        "casadi_rk": (rk20, rk20.ks, f"CasADi 'rk', {rk20.steps} RK4 steps / horizon (authors')"),
        f"casadi_rk{K}": (rkK, rkK.ks, f"CasADi 'rk', {rkK.steps} RK4 steps (1 per Ts)"),
        "casadi_cvodes": (cv, cv.ks, "CasADi 'cvodes' BDF + forward sens., reltol 1e-6 abstol 1e-8"),
        # the looser settings of each family (the fair comparison: the cheapest that reaches the model)
        "rk45 rtol 0.1": (
            lambda x0: rk45_quadrotor(system, backup, x0, K, Ts, rtol=1e-1, atol=1e-4),
            full,
            "scipy RK45, rtol 1e-1 atol 1e-4",
        ),
        "rk45 rtol 0.01": (
            lambda x0: rk45_quadrotor(system, backup, x0, K, Ts, rtol=1e-2, atol=1e-5),
            full,
            "scipy RK45, rtol 1e-2 atol 1e-5",
        ),
        "casadi_rk50": (rk50, rk50.ks, f"CasADi 'rk', {rk50.steps} RK4 steps (every 2nd sample)"),
        "casadi_cvodes reltol 1e-2": (cv2, cv2.ks, "CasADi 'cvodes', reltol 1e-2 abstol 1e-4"),
        "casadi_cvodes reltol 1e-4": (cv4, cv4.ks, "CasADi 'cvodes', reltol 1e-4 abstol 1e-6"),
        "koopman": (koop_np, full, "kcbf predict_np, 1 state"),
        "koopman_torch": (koop_torch, full, "kcbf torch predict, 1 state"),
    }

    # accuracy over all 100 states; sensitivities on the first n_sens of them
    n_sens = 10
    t0 = time.perf_counter()
    Qref = np.stack(
        [
            rk45_quadrotor(system, backup, x, K, Ts, rtol=1e-10, atol=1e-12, method="DOP853")[1]
            for x in states[:n_sens]
        ]
    )
    Qzoh = _zoh_sensitivity(system, backup, states[:n_sens], ts, Ts, K)
    t_sref = time.perf_counter() - t0
    acc = {m: {"cont": [], "zoh": [], "sens_cont": [], "sens_zoh": []} for m in methods}
    nfev = []
    for i, x0 in enumerate(states):
        for m, (fn, ks, _) in methods.items():
            xs, Q = fn(x0)
            acc[m]["cont"].append(_pos_err(xs, truth[i, ks]))
            acc[m]["zoh"].append(_pos_err(xs, zoh[i, ks]))
            if i < n_sens:
                acc[m]["sens_cont"].append(_sens_err(Q, Qref[i, ks]))
                acc[m]["sens_zoh"].append(_sens_err(Q, Qzoh[i, ks]))
        info = {}
        rk45_quadrotor(system, backup, x0, K, Ts, info=info)
        nfev.append(info["nfev"])
    rhs = quadrotor_rhs(system, backup)
    s0 = np.concatenate([states[0], np.eye(16).ravel()])
    rhs_us = float(np.median([timed(lambda: rhs(0.0, s0)) for _ in range(500)]) * 1e6)
    xs_b, _ = model.predict_np(states)  # the batched path predicts the same numbers (checked below)
    batch_err = {
        "cont": [_pos_err(xs_b[i], truth[i]) for i in range(100)],
        "zoh": [_pos_err(xs_b[i], zoh[i]) for i in range(100)],
    }
    same = float(np.abs(xs_b - np.stack([koop_np(x)[0] for x in states])).max())

    fns = {m: fn for m, (fn, _, _) in methods.items()}
    times, warm = interleaved(fns, states, args.quad_calls, args.turn)
    batched = {}
    for B in (1, 10, 100, 1000):
        xn = np.resize(states, (B, 16))
        xt = torch.from_numpy(xn.copy())
        reps = 30 if B < 1000 else 10
        t_n = [timed(lambda xn=xn: model.predict_np(xn)) / B for _ in range(reps)]
        with torch.no_grad():
            t_t = [timed(lambda xt=xt: model.predict(xt)) / B for _ in range(reps)]
        batched[B] = {"numpy": stats(t_n), "torch": stats(t_t)}

    res = {
        "machine": machine(),
        "system": "quadrotor",
        "K": K,
        "Ts": Ts,
        "ts": ts,
        "model": desc,
        "states": "100 uniform in conf/data/quadrotor_box.yaml's box, numpy default_rng(0)",
        "truth": "DOP853 rtol 1e-10 atol 1e-12 on the continuous nominal closed loop (CasADi f_pi)",
        "zoh_vs_truth_max_position_m": float(max(_pos_err(zoh[i], truth[i]) for i in range(100))),
        "rk45_nfev_median": float(np.median(nfev)),
        "rk45_nfev_range": [min(nfev), max(nfev)],
        "rk45_rhs_us_per_call": rhs_us,
        "sensitivity_states": n_sens,
        "batched_equals_single_max_abs": same,
        "calls": args.quad_calls,
        "setup_s": {"fit": t_fit, "truth_and_zoh": t_truth, "sensitivity_refs": t_sref},
        "methods": {},
    }
    for m, (_, ks, d) in methods.items():
        a = acc[m]
        res["methods"][m] = {
            **stats(times[m]),
            "in_turns": stats(warm[m]),
            "description": d,
            "outputs": len(ks),
            "max_position_error_continuous_m": max(a["cont"]),
            "median_position_error_continuous_m": float(np.median(a["cont"])),
            "max_position_error_zoh_m": max(a["zoh"]),
            "median_position_error_zoh_m": float(np.median(a["zoh"])),
            "sensitivity_rel_error_continuous": max(a["sens_cont"]),
            "sensitivity_rel_error_zoh": max(a["sens_zoh"]),
        }
    for B, v in batched.items():
        res["methods"][f"koopman_batch{B}"] = {
            **v["numpy"],
            "description": f"kcbf predict_np, batch of {B} (time per state)",
            "outputs": K + 1,
            "max_position_error_continuous_m": max(batch_err["cont"]),
            "median_position_error_continuous_m": float(np.median(batch_err["cont"])),
            "max_position_error_zoh_m": max(batch_err["zoh"]),
            "median_position_error_zoh_m": float(np.median(batch_err["zoh"])),
            "sensitivity_rel_error_continuous": res["methods"]["koopman"]["sensitivity_rel_error_continuous"],
            "sensitivity_rel_error_zoh": res["methods"]["koopman"]["sensitivity_rel_error_zoh"],
        }
    res["batched_torch"] = {B: v["torch"] for B, v in batched.items()}
    kmed = res["methods"]["koopman"]["median_ms"]
    kwarm = res["methods"]["koopman"]["in_turns"]["median_ms"]
    for r in res["methods"].values():
        r["ratio_to_koopman"] = r["median_ms"] / kmed
        if "in_turns" in r:
            r["in_turns"]["ratio_to_koopman"] = r["in_turns"]["median_ms"] / kwarm
    # the fair comparison: integrators at least as accurate as the model (vs the ZOH flow it learned), with
    # an output at every sample as the model gives, the fastest of them (median in turns)
    k_err = res["methods"]["koopman"]["max_position_error_zoh_m"]
    baselines = [m for m in methods if not m.startswith("koopman")]
    for key, outputs in (("fastest_comparable", K + 1), ("fastest_comparable_any_outputs", 0)):
        ok = [
            m
            for m in baselines
            if res["methods"][m]["max_position_error_zoh_m"] <= k_err
            and res["methods"][m]["outputs"] >= outputs
        ]
        best = min(ok, key=lambda m: res["methods"][m]["in_turns"]["median_ms"]) if ok else None
        res[key] = (
            None
            if best is None
            else {
                "name": best,
                "error_m": res["methods"][best]["max_position_error_zoh_m"],
                "outputs": res["methods"][best]["outputs"],
                "ratio": res["methods"][best]["ratio_to_koopman"],
                "ratio_in_turns": res["methods"][best]["in_turns"]["ratio_to_koopman"],
            }
        )
    res["load_average"] = os.getloadavg()
    res["peak_rss_mb"] = peak_rss_mb()

    mc = res["machine"]
    md = [
        f"Table I, quadrotor (16 states, HoverPD backup, K = {K} steps of {Ts} s), {mc['date']}, "
        f"{mc['cpu']}, torch {mc['torch']} ({mc['torch_threads']} threads); Koopman model: {desc}",
        "",
        "| method | paper mean ± std ms | median ms, call by call | mean ± std ms | "
        "ratio to kcbf 1 state | "
        f"median ms, turns of {args.turn} | ratio | outputs | "
        "max pos. err vs continuous truth | vs ZOH flow | sens. rel. err vs continuous / ZOH |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, r in res["methods"].items():
        paper = PAPER_QUAD_MS.get(m)
        paper = f"{paper[0]} ± {paper[1]}" if paper else ""
        w = r.get("in_turns")
        wcol = f"{w['median_ms']:.3f} | {w['ratio_to_koopman']:.2f}x" if w else " | "
        md.append(
            f"| {m} | {paper} | {r['median_ms']:.3f} | {r['mean_ms']:.3f} ± {r['std_ms']:.3f} | "
            f"{r['ratio_to_koopman']:.2f}x | {wcol} | {r['outputs']} | "
            f"{r['max_position_error_continuous_m']:.2e} m | "
            f"{r['max_position_error_zoh_m']:.2e} m | {r['sensitivity_rel_error_continuous']:.1e} / "
            f"{r['sensitivity_rel_error_zoh']:.1e} |"
        )
    md += ["", "| batch | numpy us/state | torch us/state |", "|---|---|---|"]
    md += [
        f"| {B} | {v['numpy']['median_ms'] * 1e3:.2f} | {v['torch']['median_ms'] * 1e3:.2f} |"
        for B, v in batched.items()
    ]
    md += [
        "",
        "- Methods: " + "; ".join(f"{m}: {d}" for m, (_, _, d) in methods.items()) + ".",
        f"- Timing: {args.quad_calls} calls per method, interleaved over the 100 states, call by call and "
        f"in turns of {args.turn} consecutive calls per method (koopman_batchB: "
        f"30/10 repeats of the batch for B < 1000 / B = 1000, per-state time). rk45: median "
        f"{res['rk45_nfev_median']:.0f} (range {min(nfev)}-{max(nfev)}) right-hand-side evaluations per "
        f"call, "
        f"{rhs_us:.0f} us each (one CasADi SX call from Python).",
        f"- Accuracy: max over 100 states of max_k ||p_k - p_ref_k|| at each method's output samples "
        f"(casadi_rk: every {K // rk20.steps}th sample, its 20 steps give no others). Continuous truth: "
        f"{res['truth']}. ZOH flow: kcbf.backup.base.rollout (pi held over ts = {ts} s, the data the "
        f"Koopman model was fitted to); the two references differ by up to "
        f"{res['zoh_vs_truth_max_position_m']:.2e} m.",
        f"- Sensitivity: max over the first {n_sens} states of max_k ||Q_k[:3] - R_k[:3]||_F / "
        f"max_k ||R_k[:3]||_F (position rows), R from DOP853 at 1e-10/1e-12 on [x; vec(Q)] (continuous) "
        f"or central differences of the batched ZOH rollout.",
        f"- Batched and single-state predict_np agree to {same:.1e}.",
        *[
            f"- Fastest baseline at least as accurate as the Koopman model ({k_err * 1e3:.0f} mm vs the ZOH "
            f"flow){what}: {f['name']} ({f['error_m'] * 1e3:.3g} mm, {f['outputs']} outputs): Koopman is "
            f"{f['ratio']:.1f}x faster call by call, {f['ratio_in_turns']:.1f}x in turns."
            for f, what in (
                (res["fastest_comparable"], ", an output at every sample"),
                (res["fastest_comparable_any_outputs"], ", any outputs"),
            )
            if f is not None
        ],
        f"- Load average during the run: {res['load_average'][0]:.1f} (2 cores).",
        f"- Setup: model {t_fit:.1f} s, references {t_truth + t_sref:.1f} s.",
        "",
        f"peak RSS {res['peak_rss_mb']:.0f} MB",
    ]
    write("table1_quadrotor", res, "\n".join(md))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", choices=("dubins", "quadrotor", "all"), default="all")
    ap.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        help="kcbf controller checkpoint to time instead of training/fitting one; used for the "
        "row of the system it was trained for (repeat for both)",
    )
    ap.add_argument("--calls", type=int, default=200, help="Dubins: timed calls per method")
    ap.add_argument("--quad-calls", type=int, default=100, help="quadrotor: timed calls per method")
    ap.add_argument(
        "--turn",
        type=int,
        default=10,
        help="second timing: methods take turns of this many consecutive calls",
    )
    args = ap.parse_args()
    from kcbf import load_controller

    ckpt = {}
    for path in args.checkpoint:
        ckpt[load_controller(path).system.name] = path
    if args.system in ("dubins", "all"):
        run_dubins(args, ckpt.get("dubins"))
    if args.system in ("quadrotor", "all"):
        try:
            import casadi  # noqa: F401
        except ImportError:
            print("casadi not installed (pip install casadi): the quadrotor rows need it (its f_pi, truth)")
            return
        run_quadrotor(args, ckpt.get("quadrotor"))


if __name__ == "__main__":
    main()
