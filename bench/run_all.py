"""`make bench`: every speed figure of issue 16 in one run, side by side with its target.

    python bench/run_all.py [--quick] [--checkpoint PATH] [--skip api filter swarm table1]

Trains the default Dubins controller once (a temporary folder) unless a checkpoint is given, then runs, each
in its own process (each sets its own thread environment before numpy and torch load):

1. bench/bench_api.py: `ctrl.predict` for one Dubins state against the numpy path, the other core idle and
   busy (a spinning process started there), torch's default threads;
2. bench/bench_filter.py: the Dubins filter step back to back (its parts timed apart) and in the closed loop;
3. bench/bench_swarm.py: crowded traffic of N = 100, 200, 500, 1000 robots, OMP_NUM_THREADS=1, collisions
   from the true states at every inner step, deadlocks counted;
4. bench/table1.py: Table I, Dubins and quadrotor, the Koopman predictor against the fastest integrator of
   comparable accuracy (and the batched 1,000 Dubins states).

Each writes its tables to bench/results/<name>.md and .json; this script prints them and then the summary
(bench/results/summary.md). --quick: fewer calls and 100 timed swarm steps instead of 300 (~5 min on 2
cores instead of ~12); the summary says which.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import speed_probe

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

FULL = {
    "api": ["--calls", "4000"],
    "filter": ["--calls", "500", "--episodes", "5"],
    "swarm": ["--agents", "100", "200", "500", "1000", "--steps", "300"],
    "table1": ["--calls", "200", "--quad-calls", "100"],
}
QUICK = {
    "api": ["--calls", "1500"],
    "filter": ["--calls", "150", "--episodes", "2"],
    "swarm": ["--agents", "100", "200", "500", "1000", "--steps", "100"],
    "table1": ["--calls", "60", "--quad-calls", "30"],
}
SCRIPTS = {
    "api": "bench_api.py",
    "filter": "bench_filter.py",
    "swarm": "bench_swarm.py",
    "table1": "table1.py",
}


def train_checkpoint() -> str:
    """The default Dubins controller (`train.py`'s defaults), trained once in a temporary folder."""
    from kcbf import pipeline
    from kcbf.config import load_config

    out = Path(tempfile.mkdtemp(prefix="kcbf-bench-"))
    pipeline.train(load_config(["progress=false", "logger=none"]), out)
    return str(out / "controller.pt")


def _load(name: str) -> dict | None:
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _mark(ok: bool | None) -> str:
    return "" if ok is None else ("met" if ok else "**not met**")


def _ratio_mark(f: dict, target: float) -> str:
    """Met call by call, met in turns only, or not met."""
    if f["ratio"] >= target:
        return "met"
    return "met in turns only" if f["ratio_in_turns"] >= target else "**not met**"


def summary(ran: dict, quick: bool, seconds: float) -> str:
    """The side-by-side table from the scripts' JSON results: ran {part: {"rc", "probe_us", ...}}, the parts
    that ran in this call (those with rc 0 are tabulated) and "end", the speed probe after the last."""
    probes = {k: v["probe_us"] for k, v in ran.items() if "probe_us" in v}
    ran = {k for k, v in ran.items() if v["rc"] == 0 and k != "end"}
    rows: list[tuple[str, str, str, str]] = []  # (what, measured, target, met)
    if probes:
        rows.append(("machine speed probe, a fixed workload (`bench/common.py`), before each part",
                     ", ".join(f"{k} {v:.1f} us" for k, v in probes.items()),
                     "(lower is faster: this VM's speed drifts ~2x)", ""))
    api = _load("public_api") if "api" in ran else None
    if api:
        runs = []
        for load in ("idle", "busy"):
            r = api["runs"][load]
            what = f"ctrl.predict, one Dubins state, other core {load} (load {r['load_average']:.1f})"
            runs.append((what, "", load, r))
        runs += [(f"ctrl.predict alone, call after call, other core {load}", " alone", load, r)
                 for load, r in api.get("alone", {}).items()]
        for what, alone, load, r in runs:
            a, n = r["ctrl.predict"], r["model.predict_np"]
            ratio, tail = a["median_us"] / n["median_us"], a["p99_us"] / a["median_us"]
            rows.append(
                (
                    what,
                    f"{a['median_us']:.1f} us median = {ratio:.2f}x numpy path{alone} "
                    f"({n['median_us']:.1f} us); p99 {a['p99_us']:.1f} us = {tail:.1f}x median",
                    "<= 2x numpy" + ("; p99 <= 3x median" if load == "busy" else ""),
                    _mark(ratio <= 2 and (load == "idle" or tail <= 3)),
                )
            )
        if "bound" in api:
            eb, so = api["bound"]["ctrl.error_bound"]["median_us"], api["bound"]["ctrl.step_one"]["median_us"]
            rows.append(("ctrl.error_bound, one Dubins state, other core idle, in turns with the filter",
                         f"{eb:.1f} us median = {eb / so:.2f}x the filter's step_one ({so:.1f} us, which "
                         "also gives Q g)", "the filter's path (no figure set)", ""))
    flt = _load("filter_step") if "filter" in ran else None
    if flt:
        whole = flt["parts"]["scenario"]["whole step"]["median_ms"] * 1e3
        b2b = flt["sets"]["scenario"]["daqp"]["step"]["median_ms"] * 1e3
        loop = flt["closed_loop"]["daqp"]["median_ms"] * 1e3
        qp = flt["parts"]["scenario"]["QP (set-up + solve)"]["median_ms"] * 1e3
        parts = "; ".join(
            f"{k} {v['median_ms'] * 1e3:.0f}"
            for k, v in flt["parts"]["scenario"].items()
            if k != "whole step" and v is not None and "median_ms" in v
        )
        load = flt["load_before"][0]
        alone = {k: v["median_ms"] * 1e3 for k, v in flt.get("alone", {}).items()}
        if alone:
            rows.append(
                (
                    f"Dubins filter step, back to back (the default step alone, load {load:.1f})",
                    ", ".join(f"{k} states {v:.0f} us median" for k, v in alone.items()),
                    "<= 100 us",
                    _mark(max(alone.values()) <= 100),
                )
            )
        rows.append(
            (
                f"Dubins filter step, in turns with the other QP paths (blocks of {flt['block']})",
                f"{b2b:.0f} us median (parts timed alone: whole {whole:.0f} us, QP {qp:.0f} us)"
                + ("" if "daqp, numpy paths" not in flt["sets"]["scenario"] else
                   f"; without the compiled kernels, same turns: "
                   f"{flt['sets']['scenario']['daqp, numpy paths']['step']['median_ms'] * 1e3:.0f} us"),
                "" if alone else "<= 100 us",
                "" if alone else _mark(b2b <= 100),
            )
        )
        rows.append(
            ("Dubins filter step, closed loop", f"{loop:.0f} us median", "<= 100 us", _mark(loop <= 100))
        )
        rows.append(("  its parts (us, median)", parts, "", ""))
    sw = _load("swarm_traffic") if "swarm" in ran else None
    if sw:
        for r in sw["rows"]:
            ok = None
            if r["N"] == 1000:
                ok = r["step_ms_median"] <= 100 and r["step_ms_p99"] <= 200 and r["collisions"] == 0
            else:
                ok = r["collisions"] == 0
            rows.append(
                (
                    f"swarm N = {r['N']}, all agents per step, {r['steps']} steps "
                    f"(load {r['load_average']:.1f})",
                    f"{r['step_ms_median']:.1f} ms median, {r['step_ms_p99']:.1f} ms p99; collisions "
                    f"{r['collisions']} (min distance {r['min_distance_m']:.3f} m); stalled ever / at end "
                    f"{r['robots_ever_stalled']} / {r['robots_stalled_at_end']}; goals {r['goals_reached']}",
                    "0 collisions" + ("; <= 100 ms median, <= 200 ms p99" if r["N"] == 1000 else ""),
                    _mark(ok),
                )
            )
    for system, target in (("dubins", 20), ("quadrotor", 50)):
        t = _load(f"table1_{system}") if "table1" in ran else None
        if not t:
            continue
        la = t.get("load_average", [float("nan")])[0]
        for key, what in (
            (
                "fastest_comparable",
                "at least as accurate" + (", every sample" if system == "quadrotor" else ""),
            ),
            (
                "fastest_comparable_any_outputs" if system == "quadrotor" else "fastest_within_2x",
                "any outputs" if system == "quadrotor" else "within 2x of its error",
            ),
        ):
            f = t.get(key)
            if f is None:
                rows.append((f"Table I {system}: fastest baseline {what}", "none qualifies", "", ""))
                continue
            rows.append(
                (
                    f"Table I {system} (load {la:.1f}): Koopman vs fastest baseline {what}",
                    f"{f['ratio']:.1f}x call by call, {f['ratio_in_turns']:.1f}x in turns ({f['name']}, "
                    f"{f['error_m'] * 1e3:.3g} mm)",
                    f">= {target}x",
                    _ratio_mark(f, target) if key == "fastest_comparable" else "",
                )
            )
        if system == "dubins":
            b = t["batched"]["1000"]
            rows.append(
                (
                    "batched 1,000 Dubins states, per state",
                    f"ctrl.predict {b['api_us_per_state']:.2f} us, numpy predict_np "
                    f"{b['numpy_us_per_state']:.2f} us, torch {b['torch_us_per_state']:.2f} us",
                    "<= 1 us",
                    _mark(b["api_us_per_state"] <= 1),
                )
            )
    md = [
        f"make bench summary ({'quick' if quick else 'full'} mode, {time.strftime('%Y-%m-%d %H:%M')}, "
        f"{os.cpu_count()} cores, load average at the end {os.getloadavg()[0]:.1f}, {seconds / 60:.1f} min)",
        "",
        "| what | measured | target | |",
        "|---|---|---|---|",
        *[f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows],
    ]
    return "\n".join(md)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer calls and steps (~5 min on 2 cores)")
    ap.add_argument("--checkpoint", default=None, help="Dubins controller checkpoint (default: train one)")
    ap.add_argument("--skip", nargs="*", default=[], choices=list(SCRIPTS), help="parts not to run")
    args = ap.parse_args()
    t0 = time.perf_counter()
    ckpt = args.checkpoint or train_checkpoint()
    opts = QUICK if args.quick else FULL
    ran = {}
    for part, script in SCRIPTS.items():
        if part in args.skip:
            continue
        cmd = [sys.executable, str(HERE / script), "--checkpoint", ckpt, *opts[part]]
        if part == "swarm":
            cmd += ["--json", str(RESULTS / "swarm_traffic.json")]
        print(f"\n$ {' '.join(cmd)}", flush=True)
        probe = speed_probe()  # the machine's speed just before this part (its phase: docs/benchmarks.md)
        ts = time.perf_counter()
        # the checkout this script lives in is what is timed, whatever the environment has installed
        path = os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")])
        env = {**os.environ, "PYTHONPATH": path}
        r = subprocess.run(cmd, cwd=HERE.parent, env=env)
        ran[part] = {"rc": r.returncode, "s": time.perf_counter() - ts, "probe_us": probe}
        if r.returncode:
            print(f"{script} failed (exit {r.returncode})", flush=True)
    ran["end"] = {"rc": 0, "probe_us": speed_probe()}
    md = summary(ran, args.quick, time.perf_counter() - t0)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "summary.md").write_text(md + "\n")
    print("\n" + md)
    sys.exit(1 if any(v["rc"] for v in ran.values()) else 0)


if __name__ == "__main__":
    main()
