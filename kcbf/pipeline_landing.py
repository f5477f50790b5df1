"""The quadrotor landing experiment (paper V.C, Fig. 2): training with near-ground data, sound bound and
conformal margins, and the three scenarios. The only module besides `kcbf.pipeline` that knows both the
task side (systems, data, simulation) and the method side (Koopman model, bound, filter).

    train_landing(cfg, run_dir)     on-policy (or box) data, EDMD (with
                                    `edmd.spectral_cap`), sound bound, conformal margins -> controller.pt
    evaluate_landing(cfg, run_dir)  scenario.variant 1, 2, 3 (or "all") -> metrics.json, rollout_<v>.npz,
                                    landing.png (Fig. 2)
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from kcbf._io import json_text, save_figure, save_npz, write_json
from kcbf.bounds.build import absorbing_states, build_error_bound
from kcbf.bounds.conformal import calibrate_conformal
from kcbf.config_checks import number, points, positive, require
from kcbf.controllers.quadrotor import LandingPD
from kcbf.data import TrajectoryDataset
from kcbf.data.landing import collect_landing_data
from kcbf.export import Controller
from kcbf.koopman.frame import frame_model
from kcbf.pipeline import (
    check_config,
    data_inputs,
    fit_model,
    get_data,
    load_checked_controller,
    make_world,
    prepare_run,
    user_path,
)
from kcbf.safety.barriers import GroundParaboloid
from kcbf.safety.landing import KoopmanPredictor, LandingCBFFilter, NominalFlowPredictor
from kcbf.sim.landing import hover_starts, landing_metrics, run_landing_episode
from kcbf.systems import make_system

log = logging.getLogger(__name__)

VARIANTS = {
    1: "collision barrier only",
    2: "+ ground barrier, nominal-model flow (no ground effect)",
    3: "+ ground barrier, Koopman model learned with ground effect",
}


def is_landing(cfg: DictConfig) -> bool:
    return str(cfg.scenario.get("type", "")) == "landing"


# ---- data ---------------------------------------------------------------------------------------------
def collect_data(
    cfg: DictConfig, system, backup, scale: float = 1.0, seed_offset: int = 0
) -> TrajectoryDataset:
    """The landing data: on-policy starts (`data.source: on_policy`, kcbf/data/landing.py) or a data box
    (any other data config). `scale` x data.n_trajectories trajectories, seed cfg.seed + seed_offset."""
    d = cfg.data
    n = max(2, int(round(scale * int(d.n_trajectories))))
    if str(d.get("source", "box")) != "on_policy":  # a data box, as kcbf.pipeline.get_data
        return get_data(cfg, system, backup, seed=int(cfg.seed) + seed_offset, n_trajectories=n)
    return collect_landing_data(
        system,
        backup,
        n,
        int(d.n_samples),
        float(d.Ts),
        float(d.ts),
        seed=int(cfg.seed) + seed_offset,
        n_runs=int(d.n_runs),
        near_ground_share=float(d.near_ground_share),
        near_ground_z=float(d.near_ground_z),
        jitter=float(d.jitter),
        progress=bool(cfg.get("progress", True)),
        **OmegaConf.to_container(d.descent, resolve=True),
    )


def _windows(data: TrajectoryDataset, K: int, backup, ts: float):
    w, idx = data.windows(K, absorbing=absorbing_states(backup, ts))
    return w, idx[:, 0]


def _container(node):
    return None if node is None else OmegaConf.to_container(node, resolve=True)


# ---- training ------------------------------------------------------------------------------------------
def train_landing(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """Fit the landing controller: model, sound bound (position, x and y carried by translation) and the
    conformal margins of `cfg.margin`. Writes controller.pt and train_metrics.json. The run folder must hold
    no outputs of an earlier run (`overwrite=true` deletes them)."""
    check_config(cfg)
    run_dir = prepare_run(cfg, run_dir, data_inputs(cfg))
    torch.manual_seed(int(cfg.seed))
    t0 = time.perf_counter()
    system, backup = make_world(cfg)
    K, ts = int(cfg.horizon), float(cfg.data.ts)
    data = collect_data(cfg, system, backup)
    t_data = time.perf_counter()
    model = fit_model(cfg, system, data, backup=backup)
    model = frame_model(model, system, str(cfg.get("predict_frame", "world")))  # kcbf/koopman/frame.py
    t_fit = time.perf_counter()
    bound = build_error_bound(
        model,
        data,
        backup,
        system.symmetry(str(cfg.bound.symmetry)),
        ts=ts,
        n_candidates=int(cfg.bound.n_candidates),
        ood_margin=float(cfg.bound.ood_margin),
        max_anchors=cfg.bound.get("max_anchors"),
        seed=int(cfg.seed),
        prop2=False,
        first_order=_container(cfg.bound.get("first_order")),
        groups=_container(cfg.bound.get("groups")),
    )
    t_bound = time.perf_counter()
    mc = cfg.margin
    cal = collect_data(cfg, system, backup, scale=float(mc.calibration_scale), seed_offset=7919)
    wc, tc = _windows(cal, K, backup, ts)
    margin = calibrate_conformal(
        lambda x: model.predict_np(x)[0],
        wc,
        tc,
        OmegaConf.to_container(mc.groups, resolve=True),
        OmegaConf.to_container(mc.regions, resolve=True),
        level=float(mc.level),
        norm_quantile=float(mc.norm_quantile),
        seed=int(cfg.seed),
        local_k=mc.get("local_k"),
        local_floor=float(mc.get("local_floor", 0.05)),
        local_model=str(mc.get("local_model", "knn")),
        local_ridge=float(mc.get("local_ridge", 0.01)),
        local_coords=_container(mc.get("local_coords")),
        at=getattr(model, "canonical_np", None),
        support_pad=mc.get("support_pad"),
    )
    t_margin = time.perf_counter()
    meta = {
        "data": data.meta,
        "n_trajectories": int(data.n_trajectories),
        "trained_at": time.time(),
        "model": getattr(model, "info", {}),
    }
    ctrl = Controller(
        system,
        backup,
        model,
        bound,
        Ts=data.Ts,
        ts=ts,
        cfg=OmegaConf.to_container(cfg, resolve=True),
        meta=meta,
        margin=margin,
    )
    ctrl.save(run_dir / "controller.pt")
    t_cert = time.perf_counter()
    cert = descent_certification(
        ctrl, system, n=int(mc.get("descent_states", 600)), seed=int(cfg.seed) + 12345,
        ground=_container(cfg.scenario.ground)
    )
    log.info(
        "final descent (%d hidden states): sound bound coverage %.3f, certifies %.1f%% of the %d safe; "
        "margins certify %.1f%%",
        cert["n_states"],
        cert["sound_coverage_joint"],
        100 * cert["sound_certified_share_of_safe"],
        cert["truly_safe"],
        100 * cert.get("margin_certified_share_of_safe", float("nan")),
    )
    metrics = {
        "final_descent": cert,
        "time_descent_check_s": time.perf_counter() - t_cert,
        "train_trajectories": int(data.n_trajectories),
        "calibration_trajectories": int(cal.n_trajectories),
        "anchors": int(bound.anchors.shape[0]),
        "dictionary_size": int(model.dictionary.D),
        "time_data_s": t_data - t0,
        "time_fit_s": t_fit - t_data,
        "time_bound_s": t_bound - t_fit,
        "time_margin_s": t_margin - t_bound,
        "gains_certified": bound.gains_certified,
        **{k: v for k, v in model.info.items() if isinstance(v, (int, float, bool))},
        "margin": margin.summary(),
    }
    write_json(run_dir / "train_metrics.json", metrics)
    if writer is not None:
        writer.add_text("train/metrics", json_text(metrics))
    log.info("landing controller: %s", run_dir / "controller.pt")
    return metrics


def final_descent_states(n: int, seed: int = 0, hover_speed: float = 497.61) -> np.ndarray:
    """Hidden states of a slow final descent (issue 7's test set): z in [0.042, 0.1] m, v_z in [-0.3, 0]
    m/s, within 3 cm of the pad centre, nearly level and slow otherwise, rotor speeds near hover. (n, 16)."""
    rng = np.random.default_rng(seed)
    X = np.zeros((n, 16))
    X[:, 0:2] = rng.uniform(-0.03, 0.03, (n, 2))
    X[:, 2] = rng.uniform(0.042, 0.1, n)
    X[:, 3:6] = rng.uniform(-0.03, 0.03, (n, 3))
    X[:, 6:8] = rng.uniform(-0.05, 0.05, (n, 2))
    X[:, 8] = rng.uniform(-0.3, 0.0, n)
    X[:, 9:12] = rng.uniform(-0.05, 0.05, (n, 3))
    X[:, 12:16] = hover_speed * rng.uniform(0.85, 1.0, (n, 4))
    return X


def descent_certification(
    ctrl: Controller,
    world,
    n: int = 600,
    seed: int = 12345,
    *,
    ground: GroundParaboloid | dict,
    margin_m: float | None = None,
) -> dict:
    """On `final_descent_states`: does the sound bound cover the true backup (jointly over k), and which
    share of the truly safe states (true backup keeps z - z0 - c (x^2 + y^2) >= 0 for 1 s) do the sound
    bound and the conformal margins certify (robust ground barrier >= 0 at every k)? `ground`: the
    `GroundParaboloid` (or a mapping {z0, curvature}) of the scenario."""
    from kcbf.data.landing import rollout_np
    from kcbf.safety.landing import max_acceleration

    ground = GroundParaboloid.from_config(ground)
    if ground is None:
        raise ValueError("scenario.ground: the final-descent check needs the ground barrier, got null")
    m_g = max_acceleration(world) * ctrl.Ts**2 / 8 if margin_m is None else margin_m
    X = final_descent_states(n, seed, world.hover_speed)
    K = ctrl.K
    true = rollout_np(world, ctrl.backup, X, ctrl.ts, ctrl.Ts, K + 1)
    xs, _ = ctrl.model.predict_np(X)
    in_region = ctrl.backup.certified_region(torch.from_numpy(X)).numpy()
    e, binfo = ctrl.bound.evaluate_np(X, xs, in_region)
    parts = binfo.get("parts", {})
    ez, exy = parts.get("z", e), parts.get("xy", e)
    err = np.linalg.norm(xs[..., :3] - true[..., :3], axis=-1)
    err_z = np.abs(xs[..., 2] - true[..., 2])
    err_xy = np.linalg.norm(xs[..., :2] - true[..., :2], axis=-1)
    hg = ground.radial
    safe = (hg(true[..., 2], np.hypot(true[..., 0], true[..., 1])) >= 0).all(axis=1)
    r_hat = np.hypot(xs[..., 0], xs[..., 1])

    def certified(zb, rxy):
        zb, rxy = zb.copy() + m_g, rxy.copy() + m_g
        zb[:, 0] = rxy[:, 0] = 0.0
        return (hg(xs[..., 2] - zb, r_hat + rxy) >= 0).all(axis=1)

    ks = sorted({min(k, K) for k in (1, 10, 50, K)})
    out = {
        "n_states": n,
        "truly_safe": int(safe.sum()),
        "sound_coverage_joint": float(
            ((err <= e + 1e-12) & (err_z <= ez + 1e-12) & (err_xy <= exy + 1e-12)).all(axis=1).mean()
        ),
        "sound_bound_median_m": {f"k{k}": float(np.median(e[:, k])) for k in ks},
        "sound_bound_z_median_m": {f"k{k}": float(np.median(ez[:, k])) for k in ks},
        "sound_certified_share_of_safe": float(certified(ez, exy)[safe].mean())
        if safe.any()
        else float("nan"),
        "sound_certified_unsafe": int((certified(ez, exy) & ~safe).sum()),
    }
    if ctrl.margin is not None:
        mm = ctrl.margins_np(X)
        zb, rxy, za = (mm[..., ctrl.margin.group(k)] for k in ("z_below", "xy", "z_above"))
        dz = xs[..., 2] - true[..., 2]
        rxy_err = np.linalg.norm(xs[..., :2] - true[..., :2], axis=-1)
        covered = ((np.maximum(dz, 0) <= zb) & (np.maximum(-dz, 0) <= za) & (rxy_err <= rxy)).all(axis=1)
        cert = certified(zb, rxy)
        out.update(
            {
                "margin_coverage_joint": float(covered.mean()),
                "margin_certified_share_of_safe": float(cert[safe].mean()) if safe.any() else float("nan"),
                "margin_certified_unsafe": int((cert & ~safe).sum()),
            }
        )
    return out


# ---- scenarios -----------------------------------------------------------------------------------------
def _variants(cfg: DictConfig) -> list[int]:
    v = cfg.scenario.variant
    if str(v) == "all":
        return [1, 2, 3]
    vals = [int(x) for x in (v if isinstance(v, (list, tuple)) or OmegaConf.is_list(v) else [v])]
    for x in vals:
        if x not in VARIANTS:
            raise ValueError(f"scenario.variant: must be 1, 2, 3 or all, got {v!r}")
    return vals


def make_landing_filter(cfg: DictConfig, ctrl: Controller, variant: int, n_agents: int) -> LandingCBFFilter:
    sc, fc = cfg.scenario, cfg.filter
    ground = OmegaConf.to_container(sc.ground, resolve=True) if variant in (2, 3) else None
    if variant == 2:
        nominal = make_system("quadrotor", **{**ctrl.system.config(), "ground_effect": False})
        pred = NominalFlowPredictor(nominal, ctrl.backup, ctrl.K, ctrl.Ts, substeps=int(sc.nominal_substeps))
    else:
        pred = KoopmanPredictor(ctrl, str(fc.certificate))
    return LandingCBFFilter(
        pred,
        ctrl.system,
        ctrl.backup,
        n_agents,
        ground_alpha=fc.get("ground_alpha", fc.alpha),
        d_min=sc.d_min,
        ground=ground,
        buffer=fc.get("buffer", 0.01),
        drift=fc.get("drift", "end"),
        slack_cost=fc.slack_cost,
        slack_tol=fc.slack_tol,
        backend=fc.backend,
        deadline=fc.get("deadline"),
        torque_weight=fc.get("torque_weight", 1.0),
        pair_alpha=fc.get("pair_alpha"),
    )


def check_landing_scenario(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on impossible values of a landing scenario (scenario.type: landing)."""
    _variants(cfg)
    positive(cfg, "scenario.dt")
    positive(cfg, "scenario.duration")
    positive(cfg, "scenario.d_min")
    alt = number(cfg, "scenario.land_altitude")
    require(alt >= 0, "scenario.land_altitude", f"must be >= 0, got {alt}")
    starts = points(cfg, "scenario.starts", 3)
    for i, p in enumerate(starts):
        require(p[2] > alt, f"scenario.starts[{i}]", f"z = {p[2]:g} m is at or below scenario.land_altitude "
                f"= {alt:g} m (it would count as landed at once)")


def landing_controller(cfg: DictConfig, run_dir: Path) -> tuple[Controller, str]:
    """The checkpoint of `cfg.checkpoint`; when it is null, one trained with this config into
    `run_dir/train`."""
    from kcbf.export import load_controller

    if cfg.checkpoint is not None:
        path = user_path(cfg.checkpoint)
        return load_checked_controller(cfg, path), path
    path = run_dir / "train" / "controller.pt"  # train_landing refuses a `train` folder of an earlier run
    log.info("no checkpoint given: training one into %s", path.parent)
    train_landing(cfg, path.parent)
    return load_controller(path, system="quadrotor"), str(path)


def evaluate_landing(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """Run the configured variants; metrics.json holds, per variant and per quadrotor, what the issue asks."""
    from kcbf.eval.plots import plot_landing

    check_landing_scenario(cfg)
    if cfg.checkpoint is None:
        check_config(cfg)
    ckpt_in = None if cfg.checkpoint is None else user_path(cfg.checkpoint)
    run_dir = prepare_run(cfg, run_dir, {"checkpoint": ckpt_in})
    ctrl, ckpt = landing_controller(cfg, run_dir)
    sc = cfg.scenario
    world, _ = make_world(cfg)  # the world simulator (ground effect as configured)
    legacy = LandingPD(world, **OmegaConf.to_container(sc.legacy, resolve=True))
    starts = hover_starts(world, OmegaConf.to_container(sc.starts, resolve=True))
    out = {"checkpoint": ckpt, "variants": {}}
    rolls = {}
    for v in _variants(cfg):
        filt = make_landing_filter(cfg, ctrl, v, starts.shape[0])
        t0 = time.perf_counter()
        roll = run_landing_episode(
            world,
            legacy,
            starts,
            filt=filt,
            duration=float(sc.duration),
            dt=float(sc.dt),
            land_altitude=float(sc.land_altitude),
            progress=bool(cfg.get("progress", True)),
        )
        wall = time.perf_counter() - t0
        m = landing_metrics(roll, OmegaConf.to_container(sc.ground, resolve=True), float(sc.d_min))
        m.update(
            {
                "variant": v,
                "description": VARIANTS[v],
                "predictor": filt.pred.kind,
                "certificate": getattr(filt.pred, "certificate", "none"),
                "certificate_meaning": _meaning(getattr(filt.pred, "certificate", "none"), ctrl),
                "wall_time_s": wall,
                "control_steps": int(roll.u.shape[0]),
                "ground_margin_m": filt.ground_margin,
                "pair_margin_m": filt.pair_margin,
            }
        )
        out["variants"][str(v)] = m
        rolls[v] = roll
        save_npz(
            run_dir / f"rollout_{v}.npz",
            compressed=True,
            t=roll.t,
            x=roll.x,
            u=roll.u,
            u_nominal=roll.u_nominal,
            fallback=roll.fallback,
            intervened=roll.intervened,
            active=roll.active,
            landed=roll.landed,
            t_land=roll.t_land,
            impact=roll.impact,
            control_step_time=roll.control_step_time,
        )
        log.info(
            "variant %d (%s): landed %s, impact %s m/s, min ground barrier %.4g, min distance %.3f m",
            v,
            VARIANTS[v],
            roll.landed.tolist(),
            np.round(roll.impact, 3).tolist(),
            m["min_ground_barrier"],
            m["min_pairwise_distance_m"],
        )
        if writer is not None:
            for key in (
                "max_impact_speed_m_s",
                "min_pairwise_distance_m",
                "min_ground_barrier",
                "control_step_ms_median",
            ):
                if math.isfinite(m[key]):  # no landing, no pair, ...: nothing to log
                    writer.add_scalar(f"landing/variant{v}/{key}", float(m[key]), 0)
    fig = plot_landing(
        rolls, ground=OmegaConf.to_container(sc.ground, resolve=True), land_altitude=float(sc.land_altitude)
    )
    save_figure(fig, run_dir / "landing.png", dpi=120)
    if writer is not None:
        writer.add_figure("landing/fig2", fig)
    write_json(run_dir / "metrics.json", out)
    return out


def _meaning(certificate: str, ctrl: Controller) -> str:
    if certificate == "sound":
        return (
            "worst-case error bound (nearest anchor + flow gains; gains "
            + ("certified" if ctrl.bound.gains_certified else "estimated from true sensitivities")
            + ")"
        )
    if certificate == "statistical":
        m = ctrl.margin
        return (
            f"split-conformal margins, joint coverage over k and groups >= {m.level:g} on the calibration "
            "distribution (a statistical guarantee, not a certificate)"
        )
    if certificate == "model":
        return "nominal model taken as exact (no error radius)"
    return "no error radius (non-robust)"


def landing_summary(metrics: dict) -> str:
    lines = [
        "| variant | landed | max impact (m/s) | min ground barrier | min distance (m) | certificate |",
        "|---|---|---|---|---|---|",
    ]
    for v, m in metrics["variants"].items():
        landed = sum(q["landed"] for q in m["quadrotors"])
        lines.append(
            f"| {v} | {landed}/{len(m['quadrotors'])} | {m['max_impact_speed_m_s']:.3f} | "
            f"{m['min_ground_barrier']:.4f} | {m['min_pairwise_distance_m']:.3f} | {m['certificate']} |"
        )
    return "\n".join(lines)
