"""Coverage of the statistical margins (or of the sound bound) along filtered landing runs (issue 15).

    python scripts/landing_coverage.py --checkpoint PATH [--runs 20] [--level 0.95] [--scale 1]
        [--closed-loop 0] [--adaptive off|backup|simulator] [--gamma 0.005] [--margins FILE] [--json OUT]
        [--certificate statistical|sound]

--certificate sound runs the landings under filter.certificate=sound and checks the radii that filter used
(the bound's xy part and its one-sided z parts) the same way, group by group with their sides; the
checkpoint's margins then only name the groups and their sides (xy, z_below, z_above).

For each of `runs` landings (scenario 3, filter.certificate=statistical, three quadrotors from hover starts
moved by a 5 cm disc in x, y and U[-0.2, 0.2] m in altitude, seeds 0..runs-1), at every control step of
every airborne quadrotor it records the state and the margins the filter used there, then simulates the
true backup closed loop from that state with the world simulator (`kcbf.pipeline.coverage.backup_truth`)
and checks err[g, k] <= margin[g, k] for every group g and k = 0..K. Coverage = covered share of the
states whose margins were finite (elsewhere the filter falls back and uses none).

With --level / --scale / --closed-loop (--preselect, --states-per-episode, --replace) the checkpoint's
margins are first recalibrated (level, calibration trajectories as a share of data.n_trajectories,
closed-loop episodes: `margin.closed_loop`; --replace calibrates on the closed-loop windows only);
--margins FILE saves them there, or loads them from there when the file exists.
Prints a markdown table. Coverage is also reported over the certified steps only (finite margins and no
fallback: the agent-steps whose input the QP certified with these margins).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from kcbf import pipeline
from kcbf.bounds.conformal import ConformalMargin
from kcbf.config import load_config
from kcbf.export import load_controller
from kcbf.pipeline.coverage import RecordingFilter, backup_truth, coverage_along, perturbed_landing_starts


def recalibrate(cfg, ctrl, world, backup, scale: float, closed_loop: int) -> dict:
    """The checkpoint's margins calibrated again at cfg.margin.level (as `pipeline.train` does)."""
    from kcbf.pipeline.fit import calibrate_margins
    from kcbf.pipeline.training import _closed_loop_recalibration

    n_cal = max(2, round(scale * int(cfg.data.n_trajectories)))
    col = cfg.data.get("collector")
    if col is not None and col.get("n_runs") is not None and scale > 1:
        # the descents the starts are drawn from: near-ground starts are capped at the pool's, so 400
        # runs gave the pad region 718 quantile windows of 12,000 trajectories (238 of 2,000 with 400 runs)
        col.n_runs = round(scale * int(col.n_runs))
    t0 = time.perf_counter()
    cal = pipeline.get_data(cfg, world, backup, seed=int(cfg.seed) + 7919, n_trajectories=n_cal)
    ctrl.margin = calibrate_margins(cfg, ctrl, cal)
    info = {"calibration_trajectories": n_cal, "time_s": time.perf_counter() - t0,
            "descent_runs": None if col is None else int(col.get("n_runs", 0))}
    if closed_loop > 0:
        cfg.margin.closed_loop.episodes = closed_loop
        info["closed_loop"] = _closed_loop_recalibration(cfg, ctrl, world, cal)
    return info


def continue_passes(cfg, ctrl, world, closed_loop: int, start: str) -> dict:
    """Closed-loop passes (`margin.closed_loop.passes`, replace) from the margins already in `ctrl` (loaded
    from `start`): each pass calibrates on its own episodes' windows only, so no calibration data is built
    (a replacing calibration does not read it)."""
    from kcbf.pipeline.training import _closed_loop_recalibration

    cfg.margin.closed_loop.episodes = closed_loop
    cfg.margin.closed_loop.seed_offset = int(cfg.margin.closed_loop.get("seed_offset", 104729)) + 1000
    return {"continued_from": start, "closed_loop": _closed_loop_recalibration(cfg, ctrl, world, None)}


def predict_positions(ctrl, X: np.ndarray, chunk: int = 256) -> np.ndarray:
    """The model's predictions (S, K+1, n), in chunks (the sensitivities are large)."""
    return np.concatenate([ctrl.model.predict_np(X[s : s + chunk])[0] for s in range(0, X.shape[0], chunk)])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--level", type=float, default=None, help="recalibrate at this level")
    ap.add_argument("--scale", type=float, default=None, help="margin.calibration_scale of the recalibration")
    ap.add_argument("--closed-loop", type=int, default=0, help="margin.closed_loop.episodes")
    ap.add_argument("--preselect", action="store_true", help="margin.preselect=true (large calibrations)")
    ap.add_argument("--states-per-episode", type=int, default=None,
                    help="margin.closed_loop.states_per_episode")
    ap.add_argument("--replace", action="store_true",
                    help="margin.closed_loop.replace=true: calibrate on the closed-loop windows only")
    ap.add_argument("--margins", default=None, help="save the recalibrated margins here / load them")
    ap.add_argument("--adaptive", default="off", choices=("off", "backup", "simulator"))
    ap.add_argument("--gamma", type=float, default=0.005)
    ap.add_argument("--every", type=int, default=1, help="adaptive simulator: a window every N calls")
    ap.add_argument("--start-xy", type=float, default=0.05)
    ap.add_argument("--start-z", type=float, default=0.2)
    ap.add_argument("--duration", type=float, default=None, help="scenario.duration (s)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--certificate", default="statistical", choices=("statistical", "sound"),
                    help="filter.certificate of the runs (sound: the bound's radii are checked)")
    ap.add_argument("--passes", type=int, default=None, help="margin.closed_loop.passes")
    ap.add_argument("--certified-only", action="store_true",
                    help="margin.closed_loop.certified_only=true (windows from certified steps only)")
    ap.add_argument("--continue-from", default=None,
                    help="margins to start the closed-loop passes from (a --margins file of an earlier call) "
                         "instead of a first calibration; needs --replace and --closed-loop")
    ap.add_argument("--progress", action="store_true",
                    help="progress bars (the recalibration's episodes and true flows run for minutes)")
    args = ap.parse_args()
    over = [f"progress={str(args.progress).lower()}", "logger=none", "experiment=quadrotor_landing",
            f"filter.certificate={args.certificate}"]
    if args.level is not None:
        over.append(f"margin.level={args.level}")
    if args.preselect:
        over.append("margin.preselect=true")
    if args.states_per_episode is not None:
        over.append(f"margin.closed_loop.states_per_episode={args.states_per_episode}")
    if args.replace:
        over.append("margin.closed_loop.replace=true")
    if args.certified_only:
        over.append("margin.closed_loop.certified_only=true")
    if args.passes is not None:
        over.append(f"margin.closed_loop.passes={args.passes}")
    if args.continue_from and not (args.replace and args.closed_loop):
        ap.error("--continue-from: the passes calibrate on their own windows only, so it needs --replace and "
                 "--closed-loop N (the first calibration it skips would otherwise be part of the margins)")
    if args.duration is not None:
        over.append(f"scenario.duration={args.duration}")
    if args.adaptive != "off":
        over += ["filter.adaptive.enabled=true", f"filter.adaptive.source={args.adaptive}",
                 f"filter.adaptive.gamma={args.gamma}", f"filter.adaptive.every={args.every}"]
    cfg = load_config(over)
    torch.set_num_threads(1)
    ctrl = load_controller(args.checkpoint, system="quadrotor")
    world, backup = pipeline.make_world(cfg)
    cal_info = {}
    if args.margins and Path(args.margins).exists():
        ctrl.margin = ConformalMargin.from_state(torch.load(args.margins, weights_only=False))
        cal_info = {"loaded": args.margins}
    elif args.continue_from:
        ctrl.margin = ConformalMargin.from_state(torch.load(args.continue_from, weights_only=False))
        cal_info = continue_passes(cfg, ctrl, world, args.closed_loop, args.continue_from)
        if args.margins:
            torch.save(ctrl.margin.state(), args.margins)
    elif args.level is not None or args.scale is not None or args.closed_loop:
        cal_info = recalibrate(cfg, ctrl, world, backup, args.scale or 1.0, args.closed_loop)
        if args.margins:
            torch.save(ctrl.margin.state(), args.margins)
    margin = ctrl.margin
    scenario = pipeline.make_scenario(cfg)
    base = [list(p) for p in scenario.starts]
    rows, pooled = [], {"cov": [], "fin": [], "cov08": [], "reg": [], "used": []}
    t_all = time.perf_counter()
    for r in range(args.runs):
        rng = np.random.default_rng(args.seed0 + r)
        scenario.starts = perturbed_landing_starts(base, rng, args.start_xy, args.start_z)
        filt = RecordingFilter(scenario.build_filter(ctrl, world, cfg.filter, 3))
        t0 = time.perf_counter()
        ep = scenario.run(ctrl, world, filt, 3, rng=rng)
        t_run = time.perf_counter() - t0
        X, radii, fb = filt.recorded()
        true = backup_truth(world, backup, X, ctrl.ts, ctrl.Ts, ctrl.K)
        pred = predict_positions(ctrl, X)
        c = coverage_along(margin, pred, true, radii)
        R = np.stack([radii[g] for g in margin.group_names], axis=-1)
        c08 = coverage_along(margin, pred, true, 0.8 * R)
        m = ep.metrics
        landed = sum(bool(m[k]) for k in m if k.startswith("q") and k.endswith("_landed"))
        used = c["finite_mask"] & ~fb  # the steps whose input the QP certified with these margins
        cov_used = float((c["covered_mask"] & used).sum() / used.sum()) if used.any() else None
        row = {"run": r, "states": c["states"], "finite": c["finite"], "coverage": c["coverage"],
               "coverage_x0.8": c08["coverage"], "fallback_steps": int(fb.sum()),
               "certified_steps": int(used.sum()), "coverage_certified_steps": cov_used, "landed": landed,
               "max_impact_m_s": m["max_impact_speed_m_s"], "min_ground_barrier": m["min_ground_barrier"],
               "collisions": m["collisions"], "run_s": t_run,
               **{k: v for k, v in m.items() if k.startswith("adaptive_")}}
        rows.append(row)
        pooled["cov"].append(c["covered_mask"] & c["finite_mask"])
        pooled["fin"].append(c["finite_mask"])
        pooled["used"].append(used)
        pooled["cov08"].append(c08["covered_mask"] & c08["finite_mask"])
        at = getattr(ctrl.model, "canonical_np", None)
        pooled["reg"].append(margin.region_of(X if at is None else at(X)))
        brief = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}
        print(json.dumps(brief), flush=True)
    scenario.starts = base
    cov, fin, cov08, used = (np.concatenate(pooled[k]) for k in ("cov", "fin", "cov08", "used"))
    per_run = np.array([row["coverage"] for row in rows])
    reg = np.concatenate(pooled["reg"])
    by_region = {r["name"]: {"finite": int(fin[reg == i].sum()),
                             "coverage": float(cov[reg == i].sum() / max(1, fin[reg == i].sum()))}
                 for i, r in enumerate(margin.regions)}
    summary = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()} {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}",
        "checkpoint": args.checkpoint,
        "certificate": args.certificate,
        "level": margin.level if args.certificate == "statistical" else None,
        "n_cal_per_region": {r["name"]: int(n) for r, n in zip(margin.regions, margin.n_cal, strict=True)},
        "q_per_region": margin.q.tolist(),
        "calibration": cal_info,
        "adaptive": args.adaptive,
        "gamma": args.gamma if args.adaptive != "off" else None,
        "runs": args.runs,
        "states": int(fin.size),
        "finite": int(fin.sum()),
        "coverage_pooled": float(cov.sum() / max(1, fin.sum())),
        "coverage_x0.8_pooled": float(cov08.sum() / max(1, fin.sum())),
        # over the agent-steps the filter certified an input with the margins (not the fallback steps)
        "certified_steps": int(used.sum()),
        "coverage_certified_steps_pooled": float((cov & used).sum() / max(1, used.sum())),
        "coverage_run_min": float(np.nanmin(per_run)),
        "coverage_run_median": float(np.nanmedian(per_run)),
        "runs_below_level": int((per_run < (1.0 if args.certificate == "sound" else margin.level)).sum()),
        "by_region": by_region,
        "all_landed_runs": int(sum(row["landed"] == 3 for row in rows)),
        "collisions": int(sum(row["collisions"] for row in rows)),
        "wall_s": time.perf_counter() - t_all,
    }
    print("\n| level | adaptive | runs | states (finite margins) | coverage pooled | min / median per run | "
          "runs < level | margins x 0.8 | certified steps: coverage | landed 3/3 | collisions |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {summary['level'] or 'sound'} | {args.adaptive} | {args.runs} | {summary['states']} "
          f"({summary['finite']}) | "
          f"{summary['coverage_pooled']:.4f} | {summary['coverage_run_min']:.4f} / "
          f"{summary['coverage_run_median']:.4f} | {summary['runs_below_level']} | "
          f"{summary['coverage_x0.8_pooled']:.4f} | {summary['certified_steps']}: "
          f"{summary['coverage_certified_steps_pooled']:.4f} | {summary['all_landed_runs']} | "
          f"{summary['collisions']} |")
    print(json.dumps({k: v for k, v in summary.items() if k != "calibration"}, indent=None))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
