"""The fit stages: dictionary -> EDMD (closed form, gated or learned, as the dictionary's factory says) ->
prediction frame -> error bound -> optional statistical margins -> `Controller`; and the held-out check."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from kcbf.bounds.build import absorbing_states, build_error_bound
from kcbf.bounds.pac_check import checked_bound, pac_check_controller
from kcbf.data import TrajectoryDataset
from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.factories import LiftContext
from kcbf.eval.metrics import recorded_prediction_error
from kcbf.export import Controller
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.edmd import cap_spectrum, fit_gated
from kcbf.koopman.frame import frame_model
from kcbf.koopman.trainer import fixed_rows_of, train_dictionary
from kcbf.pipeline.plugins import build, spec, target_of

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

    from kcbf.backup.base import BackupPolicy
    from kcbf.systems.base import ControlAffineSystem

log = logging.getLogger(__name__)


def fit_kind(cfg: DictConfig) -> str:
    """How the configured dictionary is fitted: "closed_form", "gated" or "learned" (its factory's `fit`)."""
    return getattr(target_of(cfg.dictionary, "dictionary"), "fit", "closed_form")


def dictionary_label(cfg: DictConfig) -> str:
    """A short name of the configured dictionary for metrics and tables (its factory's name)."""
    return str(cfg.dictionary._target_).rsplit(".", 1)[-1]


def build_dictionary(
    cfg: DictConfig,
    system: ControlAffineSystem,
    backup: BackupPolicy | None = None,
    data: TrajectoryDataset | None = None,
) -> Dictionary:
    """The configured dictionary for a system (its factory, `kcbf.dictionaries.factories`).

    Args:
        cfg: the composed config (`dictionary`, `bound.symmetry`, `data.Ts`, `data.ts`, `seed`).
        system: the run's system.
        backup: its backup policy (the eigenfunction dictionary linearises its closed loop).
        data: the training data: learned dictionaries are normalised on its box; None: a dry build that only
            checks the options.

    Returns:
        The (untrained) dictionary.

    Raises:
        ValueError: options the factory refuses, naming `dictionary.<key>`.
    """
    Ts = data.Ts if data is not None else cfg.data.get("Ts")
    ctx = LiftContext(
        system=system,
        backup=backup,
        data=data,
        symmetry=system.symmetry(str(cfg.bound.symmetry)),
        Ts=None if Ts is None else float(Ts),
        ts=float(cfg.data.ts),
        seed=int(cfg.seed),
    )
    d = build(cfg.dictionary, "dictionary", ctx)
    if not isinstance(d, Dictionary):
        raise ValueError(
            f"dictionary: {cfg.dictionary._target_} built a {type(d).__name__}, not a "
            f"kcbf.dictionaries.base.Dictionary"
        )
    if d.n != system.n:
        raise ValueError(f"dictionary: lifts {d.n} states, system {system.name} has {system.n}")
    return d


def fit_model(
    cfg: DictConfig,
    system: ControlAffineSystem,
    data: TrajectoryDataset,
    backup: BackupPolicy | None = None,
    writer: SummaryWriter | None = None,
    run_dir: str | Path | None = None,
) -> KoopmanModel:
    """EDMD on the configured dictionary.

    Closed form; one closed-form block per band for a gated dictionary; for a learned one the trainer first,
    then A refit in closed form on all of `data`.

    Args:
        cfg: the composed config.
        system: the run's system.
        data: the training trajectories.
        backup: its backup policy.
        writer: a TensorBoard `SummaryWriter` for the trainer's curves, or None.
        run_dir: where the trainer keeps its checkpoints (`trainer/`), or None.

    Returns:
        The model; `model.info` holds the training record and rho(A), rho(A'), ||A||, ||C_x A^k||.

    Raises:
        ValueError: an unstable fit beyond `edmd.max_spectral_radius`, or a dictionary that cannot be built.
    """
    kind = fit_kind(cfg)
    if kind == "learned":
        return _fit_learned(cfg, system, data, backup, writer, run_dir)
    dictionary = build_dictionary(cfg, system, backup, data)
    X, Xp = data.pairs()
    if kind == "gated":
        return _fit_gated(cfg, dictionary, X, Xp)
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
        Zp = dictionary(torch.from_numpy(Xp)).numpy()
    fixed = {}
    if cfg.edmd.fix_constant:
        const = [i for i in range(dictionary.D) if np.allclose(Z[:, i], 1.0)]
        if const:
            fixed[const[0]] = np.eye(dictionary.D)[const[0]]
    A, conditioning = conditioned_fit(
        cfg,
        lambda r: fit_edmd(Z, Zp, ridge=r, increment=bool(cfg.edmd.increment), fixed_rows=fixed),
        float(cfg.edmd.ridge),
        Z,
    )
    capped = {}
    cap = cfg.edmd.get("spectral_cap")
    if cap is not None:
        rho_fit = float(np.abs(np.linalg.eigvals(A)).max())
        A, moved = cap_spectrum(A, float(cap))
        for r, row in fixed.items():
            A[r] = row
        capped = {
            "spectral_cap": float(cap),
            "eigenvalues_capped": moved,
            "spectral_radius_least_squares": rho_fit,
        }
        if moved:
            log.warning(
                "edmd.spectral_cap: least squares gave rho(A) = %.4g; %d eigenvalues shrunk to |lambda| = %g",
                rho_fit,
                moved,
                float(cap),
            )
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    model.info = {**_check_stability(cfg, model), **capped, **conditioning}
    return model


def _fit_gated(cfg: DictConfig, dictionary, X: np.ndarray, Xp: np.ndarray) -> KoopmanModel:
    """One closed-form EDMD block per band (`dictionary.fit_bands`, kcbf/koopman/edmd.py `fit_gated`)."""
    if cfg.edmd.get("spectral_cap") is not None:
        raise ValueError(
            "edmd.spectral_cap is not supported with a gated dictionary (it would mix the blocks)"
        )
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
    A, conditioning = conditioned_fit(
        cfg,
        lambda r: fit_gated(
            dictionary,
            X,
            Xp,
            dictionary.fit_bands,
            ridge=r,
            increment=bool(cfg.edmd.increment),
            fix_constant=bool(cfg.edmd.fix_constant),
        ),
        float(cfg.edmd.ridge),
        Z,
    )
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    model.info = {**_check_stability(cfg, model), "blocks": dictionary.P, **conditioning}
    return model


def _fit_learned(cfg: DictConfig, system, data: TrajectoryDataset, backup, writer, run_dir) -> KoopmanModel:
    dictionary = build_dictionary(cfg, system, backup, data)
    t = cfg.trainer
    M = data.n_trajectories
    if M < 2:
        raise ValueError(f"trainer.val_fraction: need >= 2 training trajectories to hold some out, got {M}")
    k = min(M - 1, max(1, round((1 - float(t.val_fraction)) * M)))
    fit_part, stop_part = data.split(k / M, seed=int(cfg.seed))
    t0 = time.perf_counter()
    dictionary, _, hist = train_dictionary(
        dictionary, fit_part, stop_part, cfg, writer=writer, run_dir=run_dir, resume=bool(t.resume)
    )
    # refit A on all training trajectories, closed form, with the head's per-pair ridge
    X, Xp = data.pairs()
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
        Zp = dictionary(torch.from_numpy(Xp)).numpy()
    fixed = fixed_rows_of(dictionary, data.Ts, bool(cfg.edmd.fix_constant))
    A, conditioning = conditioned_fit(
        cfg,
        lambda r: fit_edmd(Z, Zp, ridge=r, increment=bool(cfg.edmd.increment), fixed_rows=fixed),
        float(t.ridge) * Z.shape[0],
        Z,
    )
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    info = {
        "train_time_s": time.perf_counter() - t0,
        "epochs_run": len(hist["epoch"]),
        "best_epoch": int(hist["best_epoch"][0]),
        "best_val_err": float(hist["best_val"][0]),
    }
    if hasattr(dictionary, "continuous_eigenvalues"):
        info["eigenvalues_continuous"] = [
            [float(v.real), float(v.imag)] for v in dictionary.continuous_eigenvalues()
        ]
    model.info = {**info, **_check_stability(cfg, model), **conditioning}
    return model


def scaled_norm(A: np.ndarray, Z: np.ndarray) -> float:
    """||S^-1 A S||_2 with S = diag(RMS of the lifted data's columns): the norm of the one-step map between
    unit-RMS features. The raw ||A|| mixes the features' units (rotor speeds ~500 rad/s beside features of
    ~1e-3: ||A|| ~ 1e6 for a well-posed fit), this one does not.

    Args:
        A: (D, D) the fitted matrix.
        Z: (N, D) the lifted training states.

    Returns:
        The scaled spectral norm.
    """
    s = np.sqrt(np.mean(np.asarray(Z, dtype=np.float64) ** 2, axis=0))
    s[s < 1e-300] = 1.0
    return float(np.linalg.norm(A * s[None, :] / s[:, None], 2))


def conditioned_fit(cfg: DictConfig, fit, ridge: float, Z: np.ndarray) -> tuple[np.ndarray, dict]:
    """Fit A, and refit with a larger ridge while its scaled norm (`scaled_norm`) exceeds
    ``edmd.max_scaled_norm``: each try multiplies the ridge by 10 (from at least 1e-9), up to
    ``edmd.max_ridge``; every refit is logged with its reason.

    Args:
        cfg: the composed config (``edmd.max_scaled_norm``: null disables the check; ``edmd.max_ridge``).
        fit: ridge -> (D, D) A (the closed-form fit, in the ridge units of its caller).
        ridge: the configured ridge.
        Z: (N, D) the lifted training states.

    Returns:
        (A, info): info holds norm_A_scaled, and ridge_used / ridge_configured when the ridge was raised.

    Raises:
        ValueError: naming edmd.max_scaled_norm, when even the largest ridge leaves the norm above it.
    """
    limit = cfg.edmd.get("max_scaled_norm")
    A = fit(ridge)
    norm = scaled_norm(A, Z)
    info = {"norm_A_scaled": norm}
    if limit is None or norm <= float(limit):
        return A, info
    top = float(cfg.edmd.get("max_ridge", 1.0))
    r, first = max(10.0 * ridge, 1e-9), norm
    while r <= top * (1 + 1e-12):
        prev = norm
        A = fit(r)
        norm = scaled_norm(A, Z)
        log.warning(
            "edmd.max_scaled_norm: the fit has ||S^-1 A S|| = %.4g > %g (ill-conditioned least squares: "
            "nearly collinear features); refitting with ridge %.3g: ||S^-1 A S|| = %.4g, ||A|| = %.4g",
            prev,
            float(limit),
            r,
            norm,
            float(np.linalg.norm(A, 2)),
        )
        info = {"norm_A_scaled": norm, "ridge_used": r, "ridge_configured": ridge}
        if norm <= float(limit):
            return A, info
        r *= 10.0
    raise ValueError(
        f"edmd.max_scaled_norm: the fitted A has ||S^-1 A S|| = {first:.4g} > {float(limit):g} (S: the "
        f"features' RMS) and still {norm:.4g} with ridge up to edmd.max_ridge = {top:g}; refusing an "
        "ill-conditioned model. Remove nearly collinear features, raise edmd.max_ridge, or set "
        "edmd.max_scaled_norm=null"
    )


def _check_stability(cfg: DictConfig, model: KoopmanModel) -> dict:
    summ = model.spectral_summary()
    mr = cfg.edmd.get("max_spectral_radius")
    if mr is not None and summ["spectral_radius_dynamic"] > float(mr):
        raise ValueError(
            f"edmd.max_spectral_radius: the fitted A has rho(A') = {summ['spectral_radius_dynamic']:.6g} > "
            f"{float(mr):g} (A' = A without the constant's eigenvalue 1); refusing to export an unstable "
            "model. Raise trainer.stability.weight or lower trainer.stability.target (learned dictionaries),"
            " raise edmd.ridge, or set edmd.spectral_cap"
        )
    return summ


def _container(node):
    return None if node is None else OmegaConf.to_container(node, resolve=True)


def fit_controller(
    cfg: DictConfig,
    system: ControlAffineSystem,
    backup: BackupPolicy,
    data: TrajectoryDataset,
    writer: SummaryWriter | None = None,
    run_dir: str | Path | None = None,
    components: dict | None = None,
) -> Controller:
    """The model (`fit_model`), its prediction frame (``predict_frame``, a frame the system declares) and the
    error bound of `cfg.bound` on the data, as a controller (without margins: `calibrate_margins`).

    Args:
        cfg: the composed config.
        system: the run's system.
        backup: its backup policy.
        data: the training trajectories (the bound's anchors).
        writer: a TensorBoard `SummaryWriter`, or None.
        run_dir: the run folder (the trainer's checkpoints), or None.
        components: the class paths and options of the system and backup (`kcbf.pipeline.world.world_specs`;
            None: from the objects, their class and ``config()``), recorded in the checkpoint.

    Returns:
        The controller, ready to save.
    """
    ts = float(cfg.data.ts)
    cfg_Ts = cfg.data.get("Ts")
    if cfg_Ts is None or abs(data.Ts - float(cfg_Ts)) > 1e-12:
        log.info("data sampled every %g s (data.Ts=%s): using the data's", data.Ts, cfg_Ts)
    model = fit_model(cfg, system, data, backup=backup, writer=writer, run_dir=run_dir)
    model = frame_model(model, system, str(cfg.get("predict_frame", "world")))
    b = cfg.bound
    bound = build_error_bound(
        model,
        data,
        backup,
        system.symmetry(str(b.symmetry)),
        ts=ts,
        n_candidates=int(b.n_candidates),
        ood_margin=float(b.ood_margin),
        max_anchors=b.get("max_anchors"),
        seed=int(cfg.seed),
        prop2=bool(b.get("prop2", True)),
        first_order=_container(b.get("first_order")),
        groups=_container(b.get("groups")),
        gains=str(b.get("gains", "auto")),
        pac=_container(b.get("pac")),
        region=_container(b.get("region")),
        progress=bool(cfg.get("progress", False)),
        certifier=str(b.get("certifier", "auto")),
        interval=_container(b.get("interval")),
    )
    cfg_plain = OmegaConf.to_container(cfg, resolve=True)
    if components is None:  # the Python route: the objects say what they are
        components = {"system": spec(system), "backup": spec(backup)}
    for key in ("system", "backup"):  # what was trained: the classes and options, not the config's defaults
        if key in components:
            cfg_plain[key] = {"_target_": components[key]["class"], **components[key]["config"]}
    meta = {
        "data": data.meta,
        "n_trajectories": int(data.n_trajectories),
        "trained_at": time.time(),
        "model": getattr(model, "info", {}),
    }
    ctrl = Controller(
        system, backup, model, bound, Ts=data.Ts, ts=ts, cfg=cfg_plain, meta=meta, components=components
    )
    pc = _container(b.get("pac_check"))
    if pc is not None:  # the scenario approach on the whole bound, on a stated box (kcbf.bounds.pac_check)
        res = pac_check_controller(ctrl, pc, seed=int(cfg.seed), progress=bool(cfg.get("progress", False)))
        ctrl.bound = checked_bound(bound, res)
        a = res["assumptions"]
        for i, c in enumerate(a.get("checks", [a])):
            log.info("bound.pac_check%s: %d samples, scale needed %.3g, %.0f s; pac (eps %g, beta %g) for "
                     "states %s", f" box {i}" if "checks" in a else "", c["n_samples"], c["needed"],
                     c["time_s"], a["eps"], a["beta"], c["distribution"])
        log.info("bound.pac_check: scale kept %.3g; the bound is pac inside the checked box%s, its own kind "
                 "elsewhere", a["scale"], "es" if "checks" in a else "")
    return ctrl


def calibrate_margins(cfg: DictConfig, ctrl: Controller, cal: TrajectoryDataset,
                      extra: tuple[np.ndarray, np.ndarray] | None = None, replace: bool = False):
    """The split-conformal margins of `cfg.margin` (`kcbf.bounds.conformal`) on the calibration data `cal`:
    a statistical alternative to the bound, named as such in the checkpoint.

    extra: None, or (windows (M, K+1, n), group index (M,)) more calibration windows (closed-loop ones,
    `kcbf.pipeline.coverage.closed_loop_windows`); each group counts as a trajectory of its own (one window
    per group and region). replace: calibrate on `extra` only (`cal` is not read and may be None)."""
    from kcbf.bounds.conformal import calibrate_conformal

    mc = cfg.margin
    model = ctrl.model
    if replace and extra is None:
        raise ValueError("calibrate_margins: replace=True needs the extra windows it replaces the data with")
    if extra is not None:
        ew, ei = np.asarray(extra[0], dtype=np.float64), np.asarray(extra[1], dtype=np.int64)
    if replace:
        windows, traj = ew, ei
    else:
        if bool(mc.get("preselect", False)):
            windows, traj = _preselected_windows(cfg, ctrl, cal)
        else:
            windows, idx = cal.windows(ctrl.K, absorbing=absorbing_states(ctrl.backup, ctrl.ts))
            traj = idx[:, 0]
        if extra is not None:
            windows = np.concatenate((windows, ew))
            traj = np.concatenate((traj, traj.max(initial=-1) + 1 + ei))
    return calibrate_conformal(
        lambda x: model.predict_np(x)[0],
        windows,
        traj,
        _container(mc.groups),
        _container(mc.regions),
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


def _preselected_windows(cfg: DictConfig, ctrl: Controller, cal: TrajectoryDataset):
    """`margin.preselect`: per trajectory and region, one window drawn at random among those starting there
    (what `calibrate_conformal` keeps anyway), built without materialising every window first (2000
    trajectories of 151 samples hold 1.3 GB of windows at K = 100; the 12,000 that level 0.999 needs, 8 GB).
    Only windows whose K-step future was recorded count (no absorbing-state padding). -> (M, K+1, n), (M,)."""
    from kcbf.bounds.conformal import ConformalMargin

    K, x, lengths = ctrl.K, cal.x, np.asarray(cal.lengths)
    regions, groups = _container(cfg.margin.regions), _container(cfg.margin.groups)
    proto = ConformalMargin(groups, regions, np.ones((len(regions), len(groups), K + 1)),
                            np.ones(len(regions)), np.zeros(len(regions)), 0.5)
    n_starts = np.maximum(lengths - K, 0)
    ti = np.repeat(np.arange(lengths.size), n_starts)
    j = np.concatenate([np.arange(n) for n in n_starts]) if ti.size else np.zeros(0, np.int64)
    S = x[ti, j]
    at = getattr(ctrl.model, "canonical_np", None)
    reg = proto.region_of(S if at is None else np.asarray(at(S)))
    keep = reg >= 0
    ti, j, reg = ti[keep], j[keep], reg[keep]
    rng = np.random.default_rng(int(cfg.seed) + 1)
    order = np.lexsort((rng.random(ti.size), reg, ti))  # random order within each (trajectory, region)
    ti, j, reg = ti[order], j[order], reg[order]
    first = np.ones(ti.size, dtype=bool)
    first[1:] = (ti[1:] != ti[:-1]) | (reg[1:] != reg[:-1])
    ti, j = ti[first], j[first]
    windows = x[ti[:, None], j[:, None] + np.arange(K + 1)[None]]
    return windows, ti


def validate_controller(ctrl: Controller, data: TrajectoryDataset) -> dict:
    """The held-out check: k-step error of the model and coverage and size of the bound (jointly over k),
    beside the paper's Proposition 2 when the controller stores its constants; and the k-step error on
    recorded samples only (`val_recorded_err_*`: pooled over every recorded start and k = 1..K, and from the
    first sample only; a simulated continuation, `kcbf.data.extend_with_backup`, is never scored).

    Args:
        ctrl: the controller.
        data: held-out trajectories (every window with a recorded K-step future is checked).

    Returns:
        Flat metrics (val_err_mean_m, bound coverage, median bound at k = K, ...).
    """
    win, _ = data.windows(ctrl.K, absorbing=absorbing_states(ctrl.backup, ctrl.ts))
    x0 = torch.from_numpy(win[:, 0].copy())
    xs, _, e, _ = ctrl.predict_with_bound(x0)
    comps = list(ctrl.bound_components)
    err = np.linalg.norm(win[..., comps] - xs.numpy()[..., comps], axis=-1)  # (N, K+1)
    e = e.numpy()
    covered = (e >= err - 1e-12).all(axis=1)
    finite = np.isfinite(e[:, -1])
    ratio = e[:, 1:] / np.maximum(err[:, 1:], 1e-12)
    out = {
        "val_windows": int(win.shape[0]),
        "val_err_K_mean_m": float(err[:, -1].mean()),
        "val_err_K_max_m": float(err[:, -1].max()),
        "val_err_mean_m": float(err[:, 1:].mean()),
        "bound_coverage": float(covered.mean()),
        "bound_K_median_m": float(np.median(e[finite, -1])) if finite.any() else math.inf,
        "bound_K_max_m": float(e[finite, -1].max()) if finite.any() else math.inf,
        "bound_tightness_median": float(np.median(ratio[np.isfinite(ratio)])),
    }
    recorded = data.meta.get("recorded_lengths", data.lengths)
    for starts in ("all", "first"):
        rec = recorded_prediction_error(
            lambda x: ctrl.model.predict_np(x)[0], data.x, recorded, ctrl.K, comps, starts=starts
        )
        tag = "" if starts == "all" else "_from_first"
        out[f"val_recorded_err_mean_m{tag}"] = rec["mean"]
        out[f"val_recorded_err_max_m{tag}"] = rec["max"]
        for k in sorted({1, min(10, ctrl.K), ctrl.K}):
            out[f"val_recorded_err_k{k}_m{tag}"] = float(rec["per_k_mean"][k - 1])
    if ctrl.bound.prop2_data is not None:
        p2 = ctrl.bound.prop2(x0).numpy()
        out.update(
            {
                "prop2_K_median_m": float(np.median(p2[:, -1])),
                "prop2_coverage": float((p2 >= err - 1e-12).all(axis=1).mean()),
                "eps_max_lifted": float(ctrl.bound.prop2_data["eps_max"]),
                "lipschitz_L": float(ctrl.bound.prop2_data["L"]),
            }
        )
    out.update(
        {
            "spectral_radius_A": ctrl.model.spectral_radius(),
            "norm_ChA_K": float(ctrl.model.norms(ctrl.bound_components)[-1]),
            "gains_certified": ctrl.bound.gains_certified,
            "certificate": ctrl.bound.kind,
        }
    )
    return out


def learning_metrics(cfg: DictConfig, ctrl: Controller, data: TrajectoryDataset, t_fit: float) -> dict:
    """Training time, rho(A'), ||A|| (raw and scaled) and, for learned dictionaries, the empirical Lipschitz
    constant on the data box (10,000 random states + gradient ascent) beside the certified one on the same
    box (`lipschitz_L_certified`, the dictionary's `lipschitz_bound`) and their ratio."""
    info = ctrl.model.info if hasattr(ctrl.model, "info") else {}
    out = {
        "dictionary": dictionary_label(cfg),
        "dictionary_size": int(ctrl.model.dictionary.D),
        "train_time_s": float(info.get("train_time_s", time.perf_counter() - t_fit)),
        "spectral_radius_dynamic": float(info.get("spectral_radius_dynamic", math.nan)),
        "norm_A": float(info.get("norm_A", math.nan)),
        "norm_A_scaled": float(info.get("norm_A_scaled", math.nan)),
    }
    if "ridge_used" in info:
        out["ridge_used"] = float(info["ridge_used"])
    if fit_kind(cfg) == "learned":
        from kcbf.bounds.lipschitz import empirical_lipschitz

        states = np.concatenate([data.x[i, :L] for i, L in enumerate(data.lengths)])
        emp = empirical_lipschitz(
            ctrl.model.dictionary,
            states.min(0),
            states.max(0),
            n_samples=10_000,
            ascent_steps=50,
            seed=int(cfg.seed),
        )
        out["lipschitz_L_empirical"] = float(emp["max"])
        t_cert = time.perf_counter()
        cert = float(ctrl.model.dictionary.lipschitz_bound(states.min(0), states.max(0)))
        out["lipschitz_L_certified"] = cert
        out["lipschitz_certified_over_empirical"] = cert / out["lipschitz_L_empirical"]
        out["time_lipschitz_certificate_s"] = time.perf_counter() - t_cert
        out["epochs_run"] = int(info["epochs_run"])
        out["best_epoch"] = int(info["best_epoch"])
    return out
