"""`Landing`: quadrotors land on one pad under their legacy PD lander, supervised by decentralised robust
CBF-QPs with a ground barrier and pairwise barriers (paper V.C, Fig. 2; conf/scenario/landing.yaml).

Variants: 1 collision barrier only; 2 + ground barrier, the nominal model's flow (no ground effect) as the
predictor; 3 + ground barrier, the Koopman model learned with ground effect. The training run reports the
final-descent check of the trained controller (`train_report`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from kcbf._io import save_figure, save_npz
from kcbf.bounds.kinds import bound_kind
from kcbf.config_checks import as_number, as_points, require
from kcbf.pipeline.plugins import build
from kcbf.pipeline.scenarios.base import Episode, Scenario, certificate_metrics

VARIANTS = {
    1: "collision barrier only",
    2: "+ ground barrier, nominal-model flow (no ground effect)",
    3: "+ ground barrier, Koopman model learned with ground effect",
}


class Landing(Scenario):
    """Quadrotors land on one pad (paper V.C, ``scenario=landing``): variant 1 the collision barrier only,
    2 with the ground barrier on the nominal-model flow, 3 with it on the Koopman model.

    Args:
        starts: [[x, y, z], ...] hover positions of the quadrotors.
        legacy: the lander's config node (``_target_`` and options), built with the world system.
        variant: 1, 2, 3, a list of them, or "all".
        dt: control period (s); the input is held over it.
        duration: the longest episode (s).
        land_altitude: a quadrotor has landed at z <= this (m).
        d_min: collision distance (m).
        ground: {z0, curvature}: the ground barrier z - z0 - c (x^2 + y^2).
        nominal_substeps: RK4 steps per Ts of the nominal-model flow (variant 2).
        descent_states: hidden final-descent states of the training run's check (`train_report`).
        name: a label (`Scenario.name`).
        for_system: the system the numbers are written for (`Scenario.for_system`).

    Raises:
        ValueError: an option of the wrong type or range, naming `scenario.<key>`.
    """

    filter_kinds = ("landing",)
    filter_consumes = ("certificate",)
    report_name = "final_descent"
    trains_without_checkpoint = True

    def __init__(
        self,
        starts: Sequence[Sequence[float]],
        legacy: dict,
        variant: int | Sequence[int] | str = "all",
        dt: float = 0.005,
        duration: float = 12.0,
        land_altitude: float = 0.05,
        d_min: float = 0.15,
        ground: dict | None = None,
        nominal_substeps: int = 1,
        descent_states: int = 600,
        name: str = "landing",
        for_system: str | None = "quadrotor",
    ):
        self.name, self.for_system = str(name), for_system
        self.starts = as_points(starts, "scenario.starts", 3)
        self.variant = variant
        self._variants()  # checked now
        for key, val in (
            ("dt", dt),
            ("duration", duration),
            ("land_altitude", land_altitude),
            ("d_min", d_min),
        ):
            v = as_number(val, f"scenario.{key}")
            require(v > 0, f"scenario.{key}", f"must be > 0, got {val}")
            setattr(self, key, v)
        for i, p in enumerate(self.starts):
            require(
                p[2] > self.land_altitude,
                f"scenario.starts[{i}]",
                f"z = {p[2]:g} m is at or below "
                f"scenario.land_altitude {self.land_altitude:g} m: it has landed already",
            )
        self.ground = ground
        self.nominal_substeps, self.descent_states = int(nominal_substeps), int(descent_states)
        self.legacy = legacy

    def _variants(self) -> list[int]:
        v = self.variant
        if str(v) == "all":
            return [1, 2, 3]
        vals = list(v) if isinstance(v, (list, tuple)) else [v]
        for x in vals:
            require(x in VARIANTS, "scenario.variant", f"must be 1, 2, 3 or all, got {v!r}")
        return [int(x) for x in vals]

    def variants(self) -> list:
        return self._variants()

    def build_filter(self, ctrl, world, filter_cfg, variant=None):
        from kcbf.safety.landing import KoopmanPredictor, NominalFlowPredictor

        ground = dict(self.ground) if variant in (2, 3) and self.ground is not None else None
        if variant == 2:
            nominal = type(ctrl.system)(**{**ctrl.system.config(), "ground_effect": False})
            pred = NominalFlowPredictor(nominal, ctrl.backup, ctrl.K, ctrl.Ts, substeps=self.nominal_substeps)
        else:
            pred = KoopmanPredictor(ctrl, str(filter_cfg.get("certificate", "sound")))
        extra = {}
        ad = filter_cfg.get("adaptive")
        if ad is not None and bool(ad.get("enabled", False)):
            extra["control_period"] = self.dt
            if str(ad.get("source", "backup")) == "simulator":
                from kcbf.pipeline.coverage import backup_truth

                extra["truth"] = lambda x0: backup_truth(world, ctrl.backup, x0, ctrl.ts, ctrl.Ts, ctrl.K)
        return self.make_filter(
            filter_cfg,
            predictor=pred,
            system=ctrl.system,
            backup=ctrl.backup,
            n_agents=len(self.starts),
            d_min=self.d_min,
            ground=ground,
            **extra,
        )

    def run(
        self, ctrl, world, filt, variant=None, rng=None, noise=None, record=True, progress=False
    ) -> Episode:
        from kcbf.sim.landing import hover_starts, landing_metrics, run_landing_episode

        starts = np.array(self.starts, dtype=np.float64)
        if noise:
            starts = _perturb_positions(starts, rng, noise)
        legacy = build(self.legacy, "scenario.legacy", context={"system": world})
        t0 = time.perf_counter()
        roll = run_landing_episode(
            world,
            legacy,
            hover_starts(world, starts),
            filt=filt,
            duration=self.duration,
            dt=self.dt,
            land_altitude=self.land_altitude,
            progress=progress,
        )
        wall = time.perf_counter() - t0
        m = landing_metrics(roll, self.ground, self.d_min)
        quads = m.pop("quadrotors")
        flat = {f"q{i}_{k}": v for i, q in enumerate(quads) for k, v in q.items()}
        m.pop("final_positions", None)
        cert = getattr(filt.pred, "certificate", "none") if filt is not None else "none"
        m.update(
            {
                "scenario": self.name,
                "variant": variant,
                "description": VARIANTS.get(variant, ""),
                "predictor": getattr(getattr(filt, "pred", None), "kind", "none"),
                "certificate": cert,
                "certificate_meaning": _meaning(cert, ctrl),
                **certificate_metrics(filt),
                **{f"certificate_steps_{k}": int(v) for k, v in sorted(roll.certificate_steps.items())},
                **_adaptive_metrics(filt),
                "wall_time_s": wall,
                "control_steps": int(roll.u.shape[0]),
                "ground_margin_m": getattr(filt, "ground_margin", float("nan")),
                "pair_margin_m": getattr(filt, "pair_margin", float("nan")),
                **flat,
            }
        )
        arrays = {
            "t": roll.t,
            "x": roll.x,
            "u": roll.u,
            "u_nominal": roll.u_nominal,
            "fallback": roll.fallback,
            "intervened": roll.intervened,
            "active": roll.active,
            "landed": roll.landed,
            "t_land": roll.t_land,
            "impact": roll.impact,
            "control_step_time": roll.control_step_time,
        }
        return Episode(m, arrays, roll)

    def objective(self, metrics: dict) -> float:
        return float(metrics.get("min_ground_barrier", np.nan))

    def write(self, run_dir: Path, episodes: dict, writer=None) -> None:
        import matplotlib.pyplot as plt

        from kcbf.eval.plots import plot_landing

        for v, ep in episodes.items():
            save_npz(run_dir / f"rollout_{v}.npz", compressed=True, **ep.arrays)
            if writer is not None:
                for key in (
                    "max_impact_speed_m_s",
                    "min_pairwise_distance_m",
                    "min_ground_barrier",
                    "control_step_ms_median",
                ):
                    val = float(ep.metrics[key])
                    if np.isfinite(val):  # a missing value (no landing, no filter) is not a number to chart
                        writer.add_scalar(f"landing/variant{v}/{key}", val, 0)
        fig = plot_landing(
            {v: ep.rollout for v, ep in episodes.items()},
            ground=self.ground,
            land_altitude=self.land_altitude,
        )
        save_figure(fig, run_dir / "landing.png", dpi=120)
        if writer is not None:
            writer.add_figure("landing/fig2", fig)
        plt.close(fig)

    def summary_table(self, summary: dict) -> str:
        return landing_table(summary)

    def train_report(self, ctrl, system, seed: int) -> dict:
        """The final-descent check (`descent_certification`) of the trained controller."""
        return descent_certification(
            ctrl, system, n=self.descent_states, seed=seed + 12345, ground=self.ground
        )


def _adaptive_metrics(filt) -> dict:
    """filter.adaptive's state at the end of the episode (`ConformalFeedback.summary`), flat; {} when off."""
    fb = getattr(filt, "feedback", None)
    return {} if fb is None else {f"adaptive_{k}": v for k, v in fb.summary().items()}


def _perturb_positions(starts: np.ndarray, rng, noise: dict) -> np.ndarray:
    """Hover positions (N, 3) moved in x, y by a uniform disc of radius ``mc.start_noise.position``."""
    from kcbf.pipeline.scenarios.base import perturb_starts

    return perturb_starts(starts, rng, noise, position=(0, 1), name="a hover position")


def _meaning(certificate: str, ctrl) -> str:
    if certificate == "sound":
        check = getattr(ctrl.bound, "assumptions", {}).get("pac_check")
        return (
            "worst-case error bound (nearest anchor + flow gains; gains "
            + {"certified": "certified", "pac": "pac, the scenario approach"}.get(
                getattr(ctrl.bound, "gains_kind", ""), "estimated from true sensitivities")
            + (")" if not check else
               f"; the whole bound pac with eps {check['eps']:g}, beta {check['beta']:g} on states "
               f"{check['distribution']}, its own kind elsewhere: bound.pac_check)")
        )
    if certificate == "statistical":
        return (
            f"split-conformal margins, joint coverage over k and groups >= {ctrl.margin.level:g} on the "
            "calibration distribution (a statistical guarantee, not a certificate)"
        )
    if certificate == "model":
        return "nominal model taken as exact (no error radius)"
    return "no error radius (non-robust)"


def landing_table(metrics: dict) -> str:
    """Markdown summary of a landing evaluation (one row per variant)."""
    variants = metrics.get("variants", {str(metrics.get("variant")): metrics})
    lines = [
        "| variant | landed | max impact (m/s) | min ground barrier | min distance (m) | certificate |",
        "|---|---|---|---|---|---|",
    ]
    for v, m in variants.items():
        n = sum(1 for k in m if k.endswith("_landed") and k.startswith("q"))
        landed = sum(bool(m[k]) for k in m if k.endswith("_landed") and k.startswith("q"))
        lines.append(
            f"| {v} | {landed}/{n} | {m['max_impact_speed_m_s']:.3f} | {m['min_ground_barrier']:.4f} | "
            f"{m['min_pairwise_distance_m']:.3f} | {m['certificate']} |"
        )
    return "\n".join(lines)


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
    ctrl, world, n: int = 600, seed: int = 12345, ground: dict | None = None, margin_m: float | None = None
) -> dict:
    """On `final_descent_states`: does the sound bound cover the true backup (jointly over k), and which
    share of the truly safe states (true backup keeps z - z0 - c (x^2 + y^2) >= 0 for 1 s) do the sound
    bound and the conformal margins certify (robust ground barrier >= 0 at every k)?"""
    from kcbf.backup.base import rollout_np
    from kcbf.safety.barriers import GroundParaboloid
    from kcbf.safety.landing import sound_radii

    ground = GroundParaboloid.from_config(ground)
    require(
        ground is not None, "scenario.ground", "the final-descent check needs the ground barrier, got null"
    )
    m_g = world.max_acceleration * ctrl.Ts**2 / 8 if margin_m is None else margin_m
    X = final_descent_states(n, seed, world.hover_speed)
    K = ctrl.K
    true = rollout_np(world, ctrl.backup, X, ctrl.ts, ctrl.Ts, K + 1)
    xs, _ = ctrl.model.predict_np(X)
    in_region = ctrl.backup.certified_region(torch.from_numpy(X)).numpy()
    e, binfo = ctrl.bound.evaluate_np(X, xs, in_region)
    radii = sound_radii(e, binfo)  # what the landing filter uses: xy and the one-sided z parts
    exy, ez_below, ez_above = radii["xy"], radii["z_below"], radii["z_above"]
    ez = binfo.get("parts", {}).get("z", e)  # the two-sided z part, for comparison
    err = np.linalg.norm(xs[..., :3] - true[..., :3], axis=-1)
    dz_true = xs[..., 2] - true[..., 2]  # > 0: the truth lies below the prediction
    err_z = np.abs(dz_true)
    err_xy = np.linalg.norm(xs[..., :2] - true[..., :2], axis=-1)

    hg = ground.radial
    safe = (hg(true[..., 2], np.hypot(true[..., 0], true[..., 1])) >= 0).all(axis=1)
    r_hat = np.hypot(xs[..., 0], xs[..., 1])

    def certified(zb, rxy):
        zb, rxy = zb.copy() + m_g, rxy.copy() + m_g
        zb[:, 0] = rxy[:, 0] = 0.0
        return (hg(xs[..., 2] - zb, r_hat + rxy) >= 0).all(axis=1)

    ks = sorted({min(k, K) for k in (1, 10, 50, K)})
    kinds = ctrl.bound.kinds_np(X) if hasattr(ctrl.bound, "kinds_np") else [bound_kind(ctrl.bound)] * n
    out = {
        "n_states": n,
        "truly_safe": int(safe.sum()),
        # the kind of the sound bound at these states: "pac" inside a PAC-checked box (bound.pac_check)
        "sound_kinds": {k: kinds.count(k) for k in sorted(set(kinds))},
        "sound_coverage_joint": float(
            ((err <= e + 1e-12) & (err_z <= ez + 1e-12) & (err_xy <= exy + 1e-12)
             & (dz_true <= ez_below + 1e-12) & (-dz_true <= ez_above + 1e-12)).all(axis=1).mean()
        ),
        "sound_bound_median_m": {f"k{k}": float(np.median(e[:, k])) for k in ks},
        "sound_bound_z_median_m": {f"k{k}": float(np.median(ez[:, k])) for k in ks},
        "sound_bound_z_below_median_m": {f"k{k}": float(np.median(ez_below[:, k])) for k in ks},
        # the ground barrier needs how far the truth lies below: the one-sided part
        "sound_certified_share_of_safe": float(certified(ez_below, exy)[safe].mean())
        if safe.any()
        else float("nan"),
        "sound_certified_unsafe": int((certified(ez_below, exy) & ~safe).sum()),
        "sound_two_sided_certified_share_of_safe": float(certified(ez, exy)[safe].mean())
        if safe.any()
        else float("nan"),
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
