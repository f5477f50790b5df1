"""The only module that knows both sides: system -> backup -> data -> dictionary -> EDMD -> bound ->
checkpoint (`train`), and checkpoint -> filter -> closed loop -> metrics (`evaluate`).

Both take an OmegaConf config (the Hydra one, or `kcbf.config.load_config(...)` in tests) and a run folder.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from kcbf._io import save_figure, save_npz, write_json, write_jsonl, write_text
from kcbf.backup import make_backup
from kcbf.bounds.build import build_error_bound
from kcbf.config_checks import flag, number, positive, require, vector
from kcbf.data import TrajectoryDataset, collect_backup_data, load_dataset
from kcbf.dictionaries import LEARNED, NAMES, Dictionary, make_dictionary
from kcbf.export import Controller, load_controller
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.edmd import cap_spectrum, fit_gated
from kcbf.koopman.trainer import fixed_rows_of, resolve_device, train_dictionary
from kcbf.rundir import prepare_run_dir
from kcbf.safety.barriers import obstacles_from_list
from kcbf.safety.filter import RobustCBFFilter
from kcbf.sim.closed_loop import run_episode
from kcbf.sim.legacy import GoToGoalAndReturn
from kcbf.systems import make_system

log = logging.getLogger(__name__)


# ---- config checks --------------------------------------------------------------------------------------
def check_config(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on impossible values (numbers that are not numbers included)."""
    need = require
    horizon = number(cfg, "horizon", integer=True)
    need(horizon >= 1, "horizon", f"must be >= 1, got {horizon}")
    number(cfg, "seed", integer=True)
    flag(cfg, "overwrite")
    need(number(cfg, "edmd.ridge") >= 0, "edmd.ridge", f"must be >= 0, got {cfg.edmd.ridge}")
    need(0 <= number(cfg, "data.val_fraction") < 1, "data.val_fraction", "must be in [0, 1)")
    need(number(cfg, "bound.n_candidates", integer=True) >= 1, "bound.n_candidates", "must be >= 1")
    number(cfg, "bound.ood_margin", finite=False)
    anchors = number(cfg, "bound.max_anchors", integer=True, allow_none=True)
    need(anchors is None or anchors >= 1, "bound.max_anchors", f"must be >= 1 or null, got {anchors}")
    need(number(cfg, "data.ts") > 0, "data.ts", f"must be > 0, got {cfg.data.ts}")
    Ts = number(cfg, "data.Ts", allow_none=cfg.data.path is not None)  # null: the recorded file's
    need(Ts is None or Ts > 0, "data.Ts", f"must be > 0, got {Ts}")
    if cfg.data.path is None:
        need(number(cfg, "data.n_trajectories", integer=True) >= 2, "data.n_trajectories", "must be >= 2")
        need(number(cfg, "data.n_samples", integer=True) >= horizon + 1, "data.n_samples",
             f"must be >= horizon + 1 = {horizon + 1} so every anchor has a recorded K-step future")
    _check_learning_config(cfg, need)


def check_split(cfg: DictConfig, n_trajectories: int, source: str = "data.n_trajectories") -> None:
    """The training / validation split of `data.val_fraction` (and, for learned dictionaries, the trainer's
    own early-stopping split of the training part) must leave trajectories on each side.

    Args:
        cfg: the config.
        n_trajectories: trajectories to split.
        source: where they come from, for the message (data.n_trajectories, or data.path's file).
    """
    vf, key = float(cfg.data.val_fraction), "data.n_trajectories / data.val_fraction"
    n_train = TrajectoryDataset.split_size(n_trajectories, 1 - vf) if vf > 0 else n_trajectories
    n_val = n_trajectories - n_train
    require(n_train >= 1 and (n_val >= 1 or vf == 0), key,
            f"{n_trajectories} trajectories ({source}) split with data.val_fraction={vf:g} leave {n_train} "
            f"for training and {n_val} for validation; need >= 1 on each side (record more trajectories or "
            f"change data.val_fraction)")
    if str(cfg.dictionary.name) in LEARNED:
        require(n_train >= 2, key,
                f"{n_trajectories} trajectories ({source}) leave {n_train} for training; a learned "
                f"dictionary needs >= 2 to hold some out for early stopping (trainer.val_fraction)")


def _check_learning_config(cfg: DictConfig, need) -> None:
    """Dictionary, trainer, device and refuse-unstable options (learned dictionaries)."""
    d = cfg.dictionary
    need(str(d.name) in NAMES, "dictionary.name", f"unknown dictionary {d.name!r}; known: {', '.join(NAMES)}")

    def integer(key: str, node, least: int):
        val = node.get(key.rsplit(".", 1)[-1])
        need(isinstance(val, int) and not isinstance(val, bool) and val >= least, key,
             f"must be an integer >= {least}, got {val!r}")

    if d.name == "neural":
        for key in ("width", "depth", "features"):
            integer(f"dictionary.{key}", d, 1)
        need(str(d.activation) in ("tanh", "softplus"), "dictionary.activation",
             f"unknown {d.activation!r}; known: tanh, softplus")
    if d.name == "eigenfunction":
        for key in ("degree", "width", "depth"):
            integer(f"dictionary.{key}", d, 1)
    mr = number(cfg, "edmd.max_spectral_radius", allow_none=True)
    need(mr is None or mr > 0, "edmd.max_spectral_radius", f"must be > 0 or null, got {mr}")
    sc = cfg.edmd.get("spectral_cap")
    need(sc is None or (isinstance(sc, (int, float)) and not isinstance(sc, bool) and 0 < float(sc) <= 1.5),
         "edmd.spectral_cap", f"must be a number in (0, 1.5] or null, got {sc!r}")
    th = cfg.get("threads")
    need(th is None or (isinstance(th, int) and th >= 1), "threads",
         f"must be an integer >= 1 or null, got {th!r}")
    if cfg.get("trainer") is not None and d.name in LEARNED:
        _check_trainer_config(cfg, need, integer)
    resolve_device(str(cfg.get("device", "cpu")))


def _check_trainer_config(cfg: DictConfig, need, integer) -> None:
    t = cfg.trainer
    integer("trainer.epochs", t, 1)
    integer("trainer.patience", t, 1)
    integer("trainer.batch_size", t, 0)
    integer("trainer.stability.log2_power", t.stability, 0)
    for key, least in (("lr", None), ("weight_decay", 0), ("ridge", 0), ("min_delta", 0), ("eigen_weight", 0),
                       ("stability.weight", 0), ("stability.target", None), ("lipschitz.weight", 0),
                       ("lipschitz.target", 0)):
        val = number(cfg, f"trainer.{key}")
        if least is None:
            need(val > 0, f"trainer.{key}", f"must be > 0, got {val}")
        else:
            need(val >= least, f"trainer.{key}", f"must be >= {least}, got {val}")
    need(0 < number(cfg, "trainer.val_fraction") < 1, "trainer.val_fraction",
         f"must be in (0, 1), got {t.val_fraction}")
    need(str(t.stability.kind) in ("radius", "norm"), "trainer.stability.kind",
         f"unknown {t.stability.kind!r}; known: radius, norm")


def check_scenario(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on impossible values of `cfg.scenario` (single-agent or swarm; the
    landing scenarios: `kcbf.pipeline_landing.check_landing_scenario`). Obstacles are checked where they are
    built (kcbf.safety.barriers)."""
    positive(cfg, "scenario.duration")
    if is_swarm(cfg):
        positive(cfg, "scenario.n_agents", integer=True)
        positive(cfg, "scenario.radius")
        positive(cfg, "scenario.d_min")
        positive(cfg, "scenario.deadlock_time", allow_none=True)
        tol = number(cfg, "scenario.progress_tol")
        require(tol >= 0, "scenario.progress_tol", f"must be >= 0, got {tol}")
        vector(cfg, "scenario.center", 2)
        return
    sc = OmegaConf.to_container(cfg.system, resolve=True)
    n = make_system(sc.pop("name"), **sc).n
    vector(cfg, "scenario.start", n)
    vector(cfg, "scenario.goal", 2)


def make_world(cfg: DictConfig):
    sc = OmegaConf.to_container(cfg.system, resolve=True)
    name = sc.pop("name")
    system = make_system(name, **sc)
    bc = OmegaConf.to_container(cfg.backup, resolve=True)
    backup = make_backup(bc.pop("name"), system, **bc)
    return system, backup


def user_path(path) -> str:
    """A path from the command line, relative to where the user started the run (Hydra's original working
    directory; the current one when Hydra is not running, e.g. in tests)."""
    try:
        from hydra.utils import to_absolute_path

        return to_absolute_path(str(path))
    except ValueError:  # Hydra not initialised
        return str(path)


def load_checked_controller(cfg: DictConfig, ckpt: str) -> Controller:
    """Load a checkpoint and check it was trained for the configured system."""
    ctrl = load_controller(ckpt)
    if ctrl.system.name != cfg.system.name:
        raise ValueError(f"checkpoint: trained for system {ctrl.system.name!r}, config asks for {cfg.system.name!r}")
    return ctrl


# ---- training -------------------------------------------------------------------------------------------
def get_data(cfg: DictConfig, system, backup, seed: int | None = None,
             n_trajectories: int | None = None) -> TrajectoryDataset:
    """Simulate backup trajectories, or load recorded ones when `data.path` is set. `seed` and
    `n_trajectories` override cfg.seed and data.n_trajectories (e.g. for a calibration set)."""
    d = cfg.data
    if d.path is not None:
        ds = load_dataset(user_path(d.path), Ts=d.get("Ts"))
        if ds.n != system.n:
            raise ValueError(f"data.path: trajectories have {ds.n} states, system {system.name} has {system.n}")
        return ds
    n = int(d.n_trajectories) if n_trajectories is None else int(n_trajectories)
    return collect_backup_data(system, backup, list(d.omega_lo), list(d.omega_hi), n,
                               int(d.n_samples), float(d.Ts), float(d.ts),
                               seed=int(cfg.seed) if seed is None else int(seed),
                               progress=bool(cfg.get("progress", True)))


def build_dictionary(cfg: DictConfig, system, backup=None,
                     data: TrajectoryDataset | None = None) -> Dictionary:
    """The configured dictionary for `system`; learned ones are normalised on the box of `data` if given."""
    dc = OmegaConf.to_container(cfg.dictionary, resolve=True)
    name = dc.pop("name")
    if name in ("handcrafted", "gated"):
        dc["system"] = system.name
    if name in LEARNED:
        dc.setdefault("seed", int(cfg.seed))
        if data is not None:
            states = np.concatenate([data.x[i, :L] for i, L in enumerate(data.lengths)])
            dc["lo"], dc["hi"] = states.min(0), states.max(0)
    if name == "neural":
        auto_in, auto_ang = _lift_coords(system, str(cfg.bound.symmetry))
        if dc.get("input_coords") == "auto":
            dc["input_coords"] = auto_in
        if dc.get("angle_coords") == "auto":
            dc["angle_coords"] = [j for j in auto_ang if j in dc["input_coords"]]
    if name == "eigenfunction":
        dc.update(system=system, backup=backup, Ts=float(data.Ts if data is not None else cfg.data.Ts),
                  ts=float(cfg.data.ts))
    return make_dictionary(name, system.n, **dc)


def _lift_coords(system, symmetry_kind: str) -> tuple[list[int], list[int]]:
    """Coordinates the backup flow is not invariant to under the bound's symmetry (plus the heading of an
    SE(2) symmetry, which rotates the output), and which of them are angles (periodic or the heading)."""
    sym = system.symmetry(symmetry_kind)
    periodic = [j for j, p in zip(sym.distance_coords, sym.periods, strict=True) if p > 0]
    heading = getattr(sym, "heading", None)
    coords = sorted(set(sym.distance_coords) | ({heading} if heading is not None else set()))
    angles = sorted(set(periodic) | ({heading} if heading is not None else set()))
    return coords, angles


def fit_model(cfg: DictConfig, system, data: TrajectoryDataset, backup=None, writer=None,
              run_dir: str | Path | None = None) -> KoopmanModel:
    """Closed-form EDMD for hand-crafted/monomial dictionaries; for learned ones (neural, eigenfunction) the
    trainer first, then A is refit in closed form on all of `data`. `model.info` holds the training record
    and rho(A), rho(A'), ||A||, ||C_x A^k||; `edmd.max_spectral_radius` refuses an unstable fit."""
    name = str(cfg.dictionary.name)
    if name in LEARNED:
        return _fit_learned(cfg, system, data, backup, writer, run_dir)
    dictionary = build_dictionary(cfg, system, backup, data)
    X, Xp = data.pairs()
    if name == "gated":
        return _fit_gated(cfg, dictionary, X, Xp)
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
        Zp = dictionary(torch.from_numpy(Xp)).numpy()
    fixed = {}
    if cfg.edmd.fix_constant:
        const = [i for i in range(dictionary.D) if np.allclose(Z[:, i], 1.0)]
        if const:
            fixed[const[0]] = np.eye(dictionary.D)[const[0]]
    A = fit_edmd(Z, Zp, ridge=float(cfg.edmd.ridge), increment=bool(cfg.edmd.increment), fixed_rows=fixed)
    capped = {}
    cap = cfg.edmd.get("spectral_cap")
    if cap is not None:
        rho_fit = float(np.abs(np.linalg.eigvals(A)).max())
        A, moved = cap_spectrum(A, float(cap))
        for r, row in fixed.items():
            A[r] = row
        capped = {"spectral_cap": float(cap), "eigenvalues_capped": moved, "spectral_radius_least_squares": rho_fit}
        if moved:
            log.warning("edmd.spectral_cap: least squares gave rho(A) = %.4g; %d eigenvalues shrunk to |lambda| = %g",
                        rho_fit, moved, float(cap))
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    model.info = {**_check_stability(cfg, model), **capped}
    return model


def _fit_gated(cfg: DictConfig, dictionary, X: np.ndarray, Xp: np.ndarray) -> KoopmanModel:
    """One closed-form EDMD block per band (`dictionary.fit_bands`, kcbf/koopman/edmd.py `fit_gated`)."""
    bands = cfg.dictionary.get("fit_bands")
    if bands is None:
        raise ValueError("dictionary=gated: needs fit_bands, one [lo, hi] (null: unbounded) per block")
    bands = [tuple(b) for b in OmegaConf.to_container(bands, resolve=True)]
    if cfg.edmd.get("spectral_cap") is not None:
        raise ValueError("dictionary=gated: edmd.spectral_cap is not supported (it would mix the blocks)")
    A = fit_gated(dictionary, X, Xp, bands, ridge=float(cfg.edmd.ridge), increment=bool(cfg.edmd.increment),
                  fix_constant=bool(cfg.edmd.fix_constant))
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    model.info = {**_check_stability(cfg, model), "blocks": dictionary.P}
    return model


def _fit_learned(cfg: DictConfig, system, data: TrajectoryDataset, backup, writer, run_dir) -> KoopmanModel:
    if backup is None and cfg.dictionary.name == "eigenfunction":
        raise ValueError("dictionary=eigenfunction: fit_model needs the backup policy (backup=)")
    dictionary = build_dictionary(cfg, system, backup, data)
    t = cfg.trainer
    M = data.n_trajectories
    if M < 2:
        raise ValueError(f"trainer.val_fraction: need >= 2 training trajectories to hold some out, got {M}")
    k = min(M - 1, max(1, round((1 - float(t.val_fraction)) * M)))
    fit_part, stop_part = data.split(k / M, seed=int(cfg.seed))
    t0 = time.perf_counter()
    dictionary, _, hist = train_dictionary(dictionary, fit_part, stop_part, cfg, writer=writer,
                                           run_dir=run_dir, resume=bool(t.resume))
    # refit A on all training trajectories, closed form, with the head's per-pair ridge
    X, Xp = data.pairs()
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
        Zp = dictionary(torch.from_numpy(Xp)).numpy()
    fixed = fixed_rows_of(dictionary, data.Ts, bool(cfg.edmd.fix_constant))
    A = fit_edmd(Z, Zp, ridge=float(t.ridge) * Z.shape[0], increment=bool(cfg.edmd.increment),
                 fixed_rows=fixed)
    model = KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))
    info = {"train_time_s": time.perf_counter() - t0, "epochs_run": len(hist["epoch"]),
            "best_epoch": int(hist["best_epoch"][0]), "best_val_err": float(hist["best_val"][0])}
    if cfg.dictionary.name == "eigenfunction":
        info["eigenvalues_continuous"] = [[float(v.real), float(v.imag)]
                                          for v in dictionary.continuous_eigenvalues()]
    model.info = {**info, **_check_stability(cfg, model)}
    return model


def _check_stability(cfg: DictConfig, model: KoopmanModel) -> dict:
    summ = model.spectral_summary()
    mr = cfg.edmd.get("max_spectral_radius")
    if mr is not None and summ["spectral_radius_dynamic"] > float(mr):
        raise ValueError(
            f"edmd.max_spectral_radius: the fitted A has rho(A') = {summ['spectral_radius_dynamic']:.6g} > "
            f"{float(mr):g} "
            f"(A' = A without the constant's eigenvalue 1); refusing to export an unstable model. Raise "
            f"trainer.stability.weight or lower trainer.stability.target (learned dictionaries), raise "
            f"edmd.ridge, or set edmd.spectral_cap")
    return summ


def fit_controller(cfg: DictConfig, system, backup, data: TrajectoryDataset, writer=None,
                   run_dir: str | Path | None = None) -> Controller:
    ts = float(cfg.data.ts)
    cfg_Ts = cfg.data.get("Ts")
    if cfg_Ts is None or abs(data.Ts - float(cfg_Ts)) > 1e-12:
        log.info("data sampled every %g s (data.Ts=%s): using the data's", data.Ts, cfg_Ts)
    model = fit_model(cfg, system, data, backup=backup, writer=writer, run_dir=run_dir)
    bound = build_error_bound(model, data, backup, system.symmetry(str(cfg.bound.symmetry)), ts=ts,
                              n_candidates=int(cfg.bound.n_candidates), ood_margin=float(cfg.bound.ood_margin))
    cfg_plain = OmegaConf.to_container(cfg, resolve=True)
    meta = {"data": data.meta, "n_trajectories": int(data.n_trajectories), "trained_at": time.time(),
            "model": getattr(model, "info", {})}
    return Controller(system, backup, model, bound, Ts=data.Ts, ts=ts, cfg=cfg_plain, meta=meta)


def validate_controller(ctrl: Controller, data: TrajectoryDataset) -> dict:
    """Held-out check: k-step position error of the model, and coverage/size of the bound (jointly over k)."""
    from kcbf.bounds.build import absorbing_states

    win, _ = data.windows(ctrl.K, absorbing=absorbing_states(ctrl.backup, ctrl.ts))
    x0 = torch.from_numpy(win[:, 0].copy())
    xs, _, e, info = ctrl.predict_with_bound(x0)
    comps = list(ctrl.bound_components)
    err = np.linalg.norm(win[..., comps] - xs.numpy()[..., comps], axis=-1)  # (N, K+1)
    e = e.numpy()
    covered = (e >= err - 1e-12).all(axis=1)
    finite = np.isfinite(e[:, -1])
    ratio = e[:, 1:] / np.maximum(err[:, 1:], 1e-12)
    p2 = ctrl.bound.prop2(x0).numpy()
    return {
        "val_windows": int(win.shape[0]),
        "val_err_K_mean_m": float(err[:, -1].mean()),
        "val_err_K_max_m": float(err[:, -1].max()),
        "val_err_mean_m": float(err[:, 1:].mean()),
        "bound_coverage": float(covered.mean()),
        "bound_K_median_m": float(np.median(e[finite, -1])) if finite.any() else math.inf,
        "bound_K_max_m": float(e[finite, -1].max()) if finite.any() else math.inf,
        "bound_tightness_median": float(np.median(ratio[np.isfinite(ratio)])),
        "prop2_K_median_m": float(np.median(p2[:, -1])),
        "prop2_coverage": float((p2 >= err - 1e-12).all(axis=1).mean()),
        "spectral_radius_A": ctrl.model.spectral_radius(),
        "norm_ChA_K": float(ctrl.model.norms(ctrl.bound_components)[-1]),
        "eps_max_lifted": float(ctrl.bound.prop2_data["eps_max"]),
        "lipschitz_L": float(ctrl.bound.prop2_data["L"]),
        "gains_certified": ctrl.bound.gains_certified,
    }


def prepare_run(cfg: DictConfig, run_dir: str | Path, inputs: dict | None = None,
                keep: tuple[str, ...] = ()) -> Path:
    """`kcbf.rundir.prepare_run_dir` with the config's `overwrite`: refuse a run folder holding outputs of an
    earlier run, or (overwrite=true) delete them. `inputs`: {key: path} the run reads (never deleted)."""
    return prepare_run_dir(run_dir, flag(cfg, "overwrite"), inputs or {}, keep)


def data_inputs(cfg: DictConfig) -> dict:
    return {"data.path": None if cfg.data.path is None else user_path(cfg.data.path)}


def _resumed_outputs(cfg: DictConfig) -> tuple[str, ...]:
    """What a resumed training (trainer.resume=true, learned dictionaries) keeps of its folder."""
    resume = cfg.dictionary.name in LEARNED and flag(cfg, "trainer.resume")
    return ("trainer", "tb") if resume else ()


def train(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """Collect or load data, fit the model and the bound, write `controller.pt`, then `dataset.npz` and
    `train_metrics.json` into `run_dir` (a failed run leaves no dataset that claims to be the run's); return
    the metrics. The run folder must hold no outputs of an earlier run (`overwrite=true` deletes them)."""
    check_config(cfg)
    if cfg.data.path is None:
        check_split(cfg, int(cfg.data.n_trajectories))
    if cfg.get("threads") is not None:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    system, backup = make_world(cfg)
    if cfg.dictionary.name == "eigenfunction" and cfg.data.get("Ts") is not None:
        build_dictionary(cfg, system, backup)  # refuses a backup loop without a hyperbolic equilibrium, early
    run_dir = prepare_run(cfg, run_dir, data_inputs(cfg), keep=_resumed_outputs(cfg))
    t0 = time.perf_counter()
    data = get_data(cfg, system, backup)
    if cfg.data.path is not None:
        check_split(cfg, data.n_trajectories, f"in data.path {cfg.data.path}")
    train_data, val_data = data.split(1 - float(cfg.data.val_fraction), seed=int(cfg.seed)) \
        if float(cfg.data.val_fraction) > 0 else (data, data)
    t_fit = time.perf_counter()
    ctrl = fit_controller(cfg, system, backup, train_data, writer=writer, run_dir=run_dir)
    fit_time = time.perf_counter() - t0
    metrics = {"train_trajectories": int(train_data.n_trajectories), "fit_time_s": fit_time,
               **validate_controller(ctrl, val_data), **_learning_metrics(cfg, ctrl, train_data, t_fit)}
    ctrl.meta["train_metrics"] = metrics
    ctrl.save(run_dir / "controller.pt")
    data.save(run_dir / "dataset.npz")
    write_json(run_dir / "train_metrics.json", metrics)
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                writer.add_scalar(f"train/{k}", v)
    log.info("controller written to %s", run_dir / "controller.pt")
    return metrics


def _learning_metrics(cfg: DictConfig, ctrl: Controller, data: TrajectoryDataset, t_fit: float) -> dict:
    """Training time, rho(A'), ||A|| and, for learned dictionaries, the empirical Lipschitz constant (10,000
    random states of the data box + gradient ascent) beside the certified one (`lipschitz_L`)."""
    info = ctrl.model.info if hasattr(ctrl.model, "info") else {}
    out = {"dictionary": str(cfg.dictionary.name), "dictionary_size": int(ctrl.model.dictionary.D),
           "train_time_s": float(info.get("train_time_s", time.perf_counter() - t_fit)),
           "spectral_radius_dynamic": float(info.get("spectral_radius_dynamic", math.nan)),
           "norm_A": float(info.get("norm_A", math.nan))}
    if cfg.dictionary.name in LEARNED:
        from kcbf.bounds.lipschitz import empirical_lipschitz

        states = np.concatenate([data.x[i, :L] for i, L in enumerate(data.lengths)])
        emp = empirical_lipschitz(ctrl.model.dictionary, states.min(0), states.max(0), n_samples=10_000,
                                  ascent_steps=50, seed=int(cfg.seed))
        out["lipschitz_L_empirical"] = float(emp["max"])
        out["epochs_run"] = int(info["epochs_run"])
        out["best_epoch"] = int(info["best_epoch"])
    return out


# ---- evaluation -----------------------------------------------------------------------------------------
def make_filter(cfg: DictConfig, ctrl: Controller, obstacles) -> RobustCBFFilter:
    """The single-agent filter of `cfg.filter` (the filter checks every option, naming its key)."""
    f = cfg.filter
    return RobustCBFFilter(ctrl, obstacles, alpha=f.alpha, sample_margin=f.sample_margin, slack_cost=f.slack_cost,
                           slack_tol=f.slack_tol, robust=f.robust, ood=f.ood, backend=f.backend,
                           deadline=f.get("deadline"))


def run_scenario(cfg: DictConfig, ctrl: Controller, filtered: bool = True):
    """One single-agent episode of `cfg.scenario`. Returns (rollout, metrics, obstacles, legacy)."""
    from kcbf.eval.metrics import episode_metrics

    sc = cfg.scenario
    system = ctrl.system
    obstacles = obstacles_from_list(OmegaConf.to_container(sc.obstacles, resolve=True))
    start = np.asarray(list(sc.start), dtype=np.float64)
    legacy = GoToGoalAndReturn(start, list(sc.goal), system.max_speed, system.u_min.numpy(), system.u_max.numpy(),
                               return_to_start=bool(sc.return_to_start))
    filt = make_filter(cfg, ctrl, obstacles) if filtered else None
    roll = run_episode(system, start, legacy, filt, duration=float(sc.duration), dt=float(ctrl.Ts), ts=float(ctrl.ts),
                       progress=bool(cfg.get("progress", True)))
    return roll, episode_metrics(roll, obstacles, legacy), obstacles, legacy


def evaluate(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """Load `cfg.checkpoint`, run the scenario with the robust filter, write `metrics.json`,
    `rollout.npz` and `path.png` into `run_dir`; return the metrics."""
    from kcbf.eval.plots import plot_path

    if cfg.get("checkpoint") is None:
        raise ValueError("checkpoint: pass checkpoint=PATH/controller.pt (written by train.py)")
    check_scenario(cfg)
    ckpt = user_path(cfg.checkpoint)
    run_dir = prepare_run(cfg, run_dir, {"checkpoint": ckpt})
    ctrl = load_checked_controller(cfg, ckpt)
    roll, metrics, obstacles, _ = run_scenario(cfg, ctrl)
    metrics = {"scenario": str(cfg.scenario.name), "checkpoint": ckpt, **metrics}
    write_json(run_dir / "metrics.json", metrics)
    save_npz(run_dir / "rollout.npz", t=roll.t, x=roll.x, u=roll.u, u_nominal=roll.u_nominal,
             x_fine=roll.x_fine, fallback=roll.fallback, predictions=roll.predictions, bounds=roll.bounds,
             obstacles=np.array([[o.cx, o.cy, o.r] for o in obstacles]).reshape(-1, 3))
    fig = plot_path(roll, obstacles, start=list(cfg.scenario.start), goal=list(cfg.scenario.goal),
                    title=f"{cfg.scenario.name}: robust Koopman CBF filter")
    save_figure(fig, run_dir / "path.png", dpi=130)
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        writer.add_figure("charts/path", fig)
        hmin = _per_step_min_barrier(roll, obstacles)
        for i in range(roll.u.shape[0]):
            if np.isfinite(hmin[i]):  # NaN without obstacles
                writer.add_scalar("charts/min_true_barrier", hmin[i], i)
            writer.add_scalar("charts/intervention", float(np.linalg.norm(roll.u[i, 0] - roll.u_nominal[i, 0])), i)
            if np.isfinite(roll.bounds[i, 0, -1]):
                writer.add_scalar("charts/bound_K", float(roll.bounds[i, 0, -1]), i)
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                writer.add_scalar(f"eval/{k}", v)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return metrics


def _per_step_min_barrier(roll, obstacles) -> np.ndarray:
    if not obstacles:
        return np.full(roll.u.shape[0], np.nan)
    p = roll.x[1:, 0, :2]
    return np.min(np.stack([o.h(p) for o in obstacles], axis=1), axis=1)


def format_table(metrics: dict) -> str:
    """Markdown table of scalar metrics."""
    rows = ["| metric | value |", "|---|---|"]
    for k, v in metrics.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        rows.append(f"| {k} | {v} |")
    return "\n".join(rows)


# ---- multi-agent (paper V.B): scenario.type=swarm -------------------------------------------------------
def is_swarm(cfg: DictConfig) -> bool:
    return str(cfg.scenario.get("type", "single")) == "swarm"


def swarm_layout(cfg: DictConfig, rng: np.random.Generator | None = None, start_noise=None):
    """Starts (N, n), goals (N, 2) and obstacles of `cfg.scenario` (type swarm). `start_noise` ({position,
    heading}) replaces `scenario.start_noise`; `rng` defaults to one seeded with `cfg.seed`."""
    from kcbf.sim.multi_agent import swap_layout

    sc = cfg.scenario
    noise = start_noise if start_noise is not None else sc.start_noise
    rng = rng if rng is not None else np.random.default_rng(int(cfg.seed))
    goal_offset = sc.goal_offset if str(sc.goal_offset) == "auto" else float(sc.goal_offset)
    starts, goals = swap_layout(int(sc.n_agents), float(sc.radius), center=list(sc.center), angle0=float(sc.angle0),
                                position_noise=float(noise["position"]), heading_noise=float(noise["heading"]),
                                goal_offset=goal_offset, rng=rng)
    obstacles = obstacles_from_list(OmegaConf.to_container(sc.obstacles, resolve=True))
    return starts, goals, obstacles


def make_swarm_filter(cfg: DictConfig, ctrl: Controller, n_agents: int, obstacles):
    """The decentralised filter of `cfg.filter` (the filter checks every option, naming its key)."""
    from kcbf.safety.multi_agent import DecentralisedCBFFilter

    f = cfg.filter
    return DecentralisedCBFFilter(ctrl, n_agents, obstacles, alpha=f.alpha, d_min=cfg.scenario.d_min,
                                  max_neighbours=f.get("max_neighbours"), prune=f.get("prune", True),
                                  sample_margin=f.sample_margin, slack_cost=f.slack_cost, slack_tol=f.slack_tol,
                                  robust=f.robust, ood=f.ood, backend=f.backend, deadline=f.get("deadline"))


def run_swarm(cfg: DictConfig, ctrl: Controller, filtered: bool = True, rng: np.random.Generator | None = None,
              start_noise=None, record_predictions: bool = True, progress: bool | None = None):
    """One multi-agent episode of `cfg.scenario`. Returns (rollout, metrics, obstacles, legacies)."""
    from kcbf.eval.metrics import swarm_metrics
    from kcbf.sim.multi_agent import make_swap_legacies, run_swarm_episode

    sc = cfg.scenario
    starts, goals, obstacles = swarm_layout(cfg, rng, start_noise)
    lc = OmegaConf.to_container(sc.legacy, resolve=True) if sc.get("legacy") is not None else {}
    legacies = make_swap_legacies(ctrl.system, starts, goals, **lc)
    filt = make_swarm_filter(cfg, ctrl, len(starts), obstacles) if filtered else None
    dl = sc.get("deadlock_time")
    roll = run_swarm_episode(ctrl.system, starts, legacies, filt, duration=float(sc.duration), dt=float(ctrl.Ts),
                             ts=float(ctrl.ts), deadlock_time=None if dl is None else float(dl),
                             progress_tol=float(sc.progress_tol), record_predictions=record_predictions,
                             progress=bool(cfg.get("progress", True)) if progress is None else progress)
    return roll, swarm_metrics(roll, obstacles, legacies, d_min=float(sc.d_min)), obstacles, legacies


def swarm_controller(cfg: DictConfig, run_dir: Path) -> tuple[Controller, str]:
    """The checkpoint of `cfg.checkpoint`; when it is null, train one with this same config into
    `run_dir/train` (the default: the checkpoint is the one trained by the same experiment)."""
    if cfg.get("checkpoint") is None:  # train() refuses a `train` folder of an earlier run
        log.info("checkpoint=null: training a controller with this config into %s", run_dir / "train")
        train(cfg, run_dir / "train")
        ckpt = str(run_dir / "train" / "controller.pt")
    else:
        ckpt = user_path(cfg.checkpoint)
    return load_checked_controller(cfg, ckpt), ckpt


def _scalars(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


def _prepare_swarm_run(cfg: DictConfig, run_dir: str | Path) -> Path:
    """Scenario (and, without a checkpoint, training) config checked, then the run folder prepared."""
    check_scenario(cfg)
    if cfg.get("checkpoint") is None:
        check_config(cfg)
        if cfg.data.path is None:
            check_split(cfg, int(cfg.data.n_trajectories))
        return prepare_run(cfg, run_dir, data_inputs(cfg))
    ckpt = user_path(cfg.checkpoint)
    return prepare_run(cfg, run_dir, {"checkpoint": ckpt})


def evaluate_swarm(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """One swarm episode with the decentralised filter: writes `metrics.json`, `rollout.npz`, `paths.png`
    (Fig. 1 (b)/(c)) and, with `scenario.animation`, `swap.gif` into `run_dir`; returns the metrics."""
    import matplotlib.pyplot as plt

    from kcbf.eval.metrics import pairwise_distances
    from kcbf.eval.plots import animate_swarm, plot_swarm

    if not is_swarm(cfg):
        raise ValueError(f"scenario.type: evaluate_swarm needs a swarm scenario, got {cfg.scenario.name!r}")
    run_dir = _prepare_swarm_run(cfg, run_dir)
    ctrl, ckpt = swarm_controller(cfg, run_dir)
    roll, metrics, obstacles, _ = run_swarm(cfg, ctrl)
    metrics = {"scenario": str(cfg.scenario.name), "checkpoint": ckpt, "alpha": float(cfg.filter.alpha), **metrics}
    write_json(run_dir / "metrics.json", metrics)
    save_npz(run_dir / "rollout.npz", t=roll.t, x=roll.x, u=roll.u, u_nominal=roll.u_nominal,
             fallback=roll.fallback, predictions=roll.predictions, bounds=roll.bounds, phase=roll.phase,
             starts=roll.starts, goals=roll.goals, control_step_time=roll.control_step_time,
             obstacles=np.array([[o.cx, o.cy, o.r] for o in obstacles]).reshape(-1, 3))
    d_min = float(cfg.scenario.d_min)
    title = (f"{cfg.scenario.name}: {roll.x.shape[1]} robots, min distance "
             f"{metrics.get('min_pairwise_distance_m', float('nan')):.3f} m, collisions {metrics['collisions']}")
    fig = plot_swarm(roll, obstacles, d_min=d_min, title=title)
    save_figure(fig, run_dir / "paths.png", dpi=110)
    if bool(cfg.scenario.get("animation", False)):
        animate_swarm(roll, obstacles, run_dir / "swap.gif", d_min=d_min, title=str(cfg.scenario.name))
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        writer.add_figure("charts/paths", fig)
        if roll.x.shape[1] > 1:
            dmin = pairwise_distances(roll.x[1:, :, :2]).min(axis=(1, 2))
            for i in range(roll.u.shape[0]):
                writer.add_scalar("charts/min_pairwise_distance", float(dmin[i]), i)
        du = np.linalg.norm(roll.u - roll.u_nominal, axis=-1).mean(axis=1)
        for i in range(roll.u.shape[0]):
            writer.add_scalar("charts/intervention", float(du[i]), i)
            writer.add_scalar("charts/control_step_ms", float(roll.control_step_time[i] * 1e3), i)
        for k, v in _scalars(metrics).items():
            writer.add_scalar(f"eval/{k}", v)
    plt.close(fig)
    return metrics


def _dist_summary(values) -> dict:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if not a.size:
        return {}
    return {"min": float(a.min()), "p5": float(np.percentile(a, 5)), "median": float(np.median(a)),
            "max": float(a.max())}


def monte_carlo(cfg: DictConfig, run_dir: str | Path = ".", episodes: int | None = None, writer=None) -> dict:
    """E seeded swarm episodes (episode e: start perturbation `mc.start_noise` drawn with seed (cfg.seed, e)),
    the decentralised filter on. Writes `episodes.jsonl` (one metrics dict per episode), `summary.json`,
    `summary.md`, `min_distance_hist.png` and `worst_paths.png` (the episode with the smallest pairwise
    distance) into `run_dir`; returns the summary: collision rate, completion rate, min distance distribution."""
    import matplotlib.pyplot as plt

    from kcbf.eval.plots import plot_min_distance_histogram, plot_swarm

    if not is_swarm(cfg):
        raise ValueError(f"scenario.type: Monte Carlo runs need a swarm scenario (experiment=dubins_swarm), "
                         f"got {cfg.scenario.name!r}")
    E = int(episodes) if episodes is not None else number(cfg, "mc.episodes", integer=True)
    if E < 1:
        raise ValueError(f"mc.episodes: must be >= 1, got {E}")
    run_dir = _prepare_swarm_run(cfg, run_dir)
    ctrl, ckpt = swarm_controller(cfg, run_dir)
    noise = OmegaConf.to_container(cfg.mc.start_noise, resolve=True)
    rows, worst = [], None
    t0 = time.perf_counter()
    from tqdm.auto import tqdm

    for e in tqdm(range(E), desc="monte carlo", disable=not bool(cfg.get("progress", True)), unit="episode"):
        rng = np.random.default_rng([int(cfg.seed), e])
        roll, m, obstacles, _ = run_swarm(cfg, ctrl, rng=rng, start_noise=noise, record_predictions=False,
                                          progress=False)
        m = {"episode": e, "seed": [int(cfg.seed), e], **m}
        rows.append(m)
        key = m.get("min_pairwise_distance_m", m.get("min_obstacle_distance_m", 0.0))
        if worst is None or key < worst[0]:
            worst = (key, e, roll, obstacles)
        if writer is not None:
            for k in ("min_pairwise_distance_m", "min_obstacle_distance_m", "collisions", "completion_rate",
                      "control_step_ms_median", "fallback_steps"):
                if k in m and math.isfinite(float(m[k])):
                    writer.add_scalar(f"mc/{k}", float(m[k]), e)
    write_jsonl(run_dir / "episodes.jsonl", rows)  # all episodes or none: no half-written file
    wall = time.perf_counter() - t0
    coll = [r["collisions"] for r in rows]
    done = [r["all_completed"] for r in rows]
    dead = [r["episode"] for r in rows if r["deadlock"]]
    summary = {
        "scenario": str(cfg.scenario.name), "checkpoint": ckpt, "episodes": E, "n_agents": int(cfg.scenario.n_agents),
        "radius_m": float(cfg.scenario.radius), "obstacles": OmegaConf.to_container(cfg.scenario.obstacles),
        "alpha": float(cfg.filter.alpha), "start_noise": noise, "seed": int(cfg.seed),
        "collision_episodes": int(sum(c > 0 for c in coll)), "collision_rate": float(np.mean([c > 0 for c in coll])),
        "collisions_robot_robot": int(sum(r.get("collisions_robot_robot", 0) for r in rows)),
        "collisions_robot_obstacle": int(sum(r.get("collisions_robot_obstacle", 0) for r in rows)),
        "completion_rate": float(np.mean(done)),
        "task_completion_rate": float(np.mean([r["completion_rate"] for r in rows])),
        "deadlock_episodes": dead,
        "min_pairwise_distance_m": _dist_summary(r.get("min_pairwise_distance_m") for r in rows),
        "min_obstacle_distance_m": _dist_summary(r.get("min_obstacle_distance_m") for r in rows),
        "time_to_complete_s": _dist_summary(r["time_to_complete_s"] for r in rows),
        "fallback_steps_total": int(sum(r["fallback_steps"] for r in rows)),
        "mean_intervention": float(np.mean([r["mean_intervention"] for r in rows])),
        "control_step_ms_median": float(np.median([r.get("control_step_ms_median", np.nan) for r in rows])),
        "per_agent_ms_median": float(np.median([r.get("per_agent_ms_median", np.nan) for r in rows])),
        "wall_time_s": wall,
    }
    write_json(run_dir / "summary.json", summary)
    write_text(run_dir / "summary.md", format_mc_summary(summary) + "\n")
    d_min = float(cfg.scenario.d_min)
    mins = [r["min_pairwise_distance_m"] for r in rows if "min_pairwise_distance_m" in r]
    if mins:
        fig = plot_min_distance_histogram(np.array(mins), d_min,
                                          title=f"{cfg.scenario.name}, {summary['n_agents']} robots, {E} episodes")
        save_figure(fig, run_dir / "min_distance_hist.png", dpi=110)
        plt.close(fig)
    _, e_w, roll_w, obs_w = worst
    fig = plot_swarm(roll_w, obs_w, d_min=d_min, title=f"{cfg.scenario.name}: closest episode ({e_w})")
    save_figure(fig, run_dir / "worst_paths.png", dpi=110)
    plt.close(fig)
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        writer.add_text("mc/summary", format_mc_summary(summary))
    return summary


def format_mc_summary(s: dict) -> str:
    """One-row markdown table of a Monte Carlo summary (the README's form)."""
    d = s["min_pairwise_distance_m"]
    o = s["min_obstacle_distance_m"]
    obs = f"{o['min']:.3f} / {o['median']:.3f}" if o else "—"
    return ("| scenario | robots | episodes | collisions (robot-robot / obstacle) | completion | deadlocks | "
            "min distance m (min / p5 / median) | min obstacle clearance m (min / median) | control step ms "
            "(all agents, median) |\n|---|---|---|---|---|---|---|---|---|\n"
            f"| {s['scenario']} | {s['n_agents']} | {s['episodes']} | {s['collision_episodes']} episodes "
            f"({s['collisions_robot_robot']} / {s['collisions_robot_obstacle']}) | {s['completion_rate']:.0%} | "
            f"{len(s['deadlock_episodes'])} | {d['min']:.3f} / {d['p5']:.3f} / {d['median']:.3f} | {obs} | "
            f"{s['control_step_ms_median']:.1f} |")
