"""The only module that knows both sides: system -> backup -> data -> dictionary -> EDMD -> bound ->
checkpoint (`train`), and checkpoint -> filter -> closed loop -> metrics (`evaluate`).

Both take an OmegaConf config (the Hydra one, or `kcbf.config.load_config(...)` in tests) and a run folder.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from kcbf.backup import make_backup
from kcbf.bounds.build import build_error_bound
from kcbf.data import TrajectoryDataset, collect_backup_data, load_dataset
from kcbf.dictionaries import make_dictionary
from kcbf.export import Controller, load_controller
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.safety.barriers import obstacles_from_list
from kcbf.safety.filter import RobustCBFFilter
from kcbf.sim.closed_loop import run_episode
from kcbf.sim.legacy import GoToGoalAndReturn
from kcbf.systems import make_system

log = logging.getLogger(__name__)


# ---- config checks --------------------------------------------------------------------------------------
def check_config(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on impossible values."""
    def need(cond: bool, key: str, msg: str):
        if not cond:
            raise ValueError(f"{key}: {msg}")

    need(int(cfg.horizon) >= 1, "horizon", f"must be >= 1, got {cfg.horizon}")
    need(float(cfg.edmd.ridge) >= 0, "edmd.ridge", f"must be >= 0, got {cfg.edmd.ridge}")
    need(0 <= float(cfg.data.val_fraction) < 1, "data.val_fraction", "must be in [0, 1)")
    need(int(cfg.bound.n_candidates) >= 1, "bound.n_candidates", "must be >= 1")
    if cfg.data.path is None:
        need(int(cfg.data.n_trajectories) >= 2, "data.n_trajectories", "must be >= 2")
        need(int(cfg.data.n_samples) >= int(cfg.horizon) + 1, "data.n_samples",
             f"must be >= horizon + 1 = {int(cfg.horizon) + 1} so every anchor has a recorded K-step future")


def make_world(cfg: DictConfig):
    sc = OmegaConf.to_container(cfg.system, resolve=True)
    name = sc.pop("name")
    system = make_system(name, **sc)
    bc = OmegaConf.to_container(cfg.backup, resolve=True)
    backup = make_backup(bc.pop("name"), system, **bc)
    return system, backup


# ---- training -------------------------------------------------------------------------------------------
def get_data(cfg: DictConfig, system, backup) -> TrajectoryDataset:
    """Simulate backup trajectories, or load recorded ones when `data.path` is set."""
    d = cfg.data
    if d.path is not None:
        from hydra.utils import to_absolute_path

        try:
            path = to_absolute_path(str(d.path))
        except ValueError:  # Hydra not initialised (called from tests)
            path = str(d.path)
        ds = load_dataset(path, Ts=d.get("Ts"))
        if ds.n != system.n:
            raise ValueError(f"data.path: trajectories have {ds.n} states, system {system.name} has {system.n}")
        return ds
    return collect_backup_data(system, backup, list(d.omega_lo), list(d.omega_hi), int(d.n_trajectories),
                               int(d.n_samples), float(d.Ts), float(d.ts), seed=int(cfg.seed),
                               progress=bool(cfg.get("progress", True)))


def fit_model(cfg: DictConfig, system, data: TrajectoryDataset) -> KoopmanModel:
    dc = OmegaConf.to_container(cfg.dictionary, resolve=True)
    name = dc.pop("name")
    if name == "handcrafted":
        dc["system"] = system.name
    dictionary = make_dictionary(name, system.n, **dc)
    X, Xp = data.pairs()
    with torch.no_grad():
        Z = dictionary(torch.from_numpy(X)).numpy()
        Zp = dictionary(torch.from_numpy(Xp)).numpy()
    fixed = {}
    if cfg.edmd.fix_constant:
        const = [i for i in range(dictionary.D) if np.allclose(Z[:, i], 1.0)]
        if const:
            fixed[const[0]] = np.eye(dictionary.D)[const[0]]
    A = fit_edmd(Z, Zp, ridge=float(cfg.edmd.ridge), increment=bool(cfg.edmd.increment), fixed_rows=fixed)
    return KoopmanModel(dictionary, torch.from_numpy(A), int(cfg.horizon))


def fit_controller(cfg: DictConfig, system, backup, data: TrajectoryDataset) -> Controller:
    ts = float(cfg.data.ts)
    if abs(data.Ts - float(cfg.data.Ts)) > 1e-12:
        log.info("data sampled every %g s (config says %g): using the data's", data.Ts, cfg.data.Ts)
    model = fit_model(cfg, system, data)
    bound = build_error_bound(model, data, backup, system.symmetry(str(cfg.bound.symmetry)), ts=ts,
                              n_candidates=int(cfg.bound.n_candidates), ood_margin=float(cfg.bound.ood_margin))
    cfg_plain = OmegaConf.to_container(cfg, resolve=True)
    meta = {"data": data.meta, "n_trajectories": int(data.n_trajectories), "trained_at": time.time()}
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


def train(cfg: DictConfig, run_dir: str | Path = ".", writer=None) -> dict:
    """Collect or load data, fit the model and the bound, write `controller.pt`, `dataset.npz` and
    `train_metrics.json` into `run_dir`; return the metrics."""
    check_config(cfg)
    torch.manual_seed(int(cfg.seed))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    system, backup = make_world(cfg)
    t0 = time.perf_counter()
    data = get_data(cfg, system, backup)
    data.save(run_dir / "dataset.npz")
    train_data, val_data = data.split(1 - float(cfg.data.val_fraction), seed=int(cfg.seed)) \
        if float(cfg.data.val_fraction) > 0 else (data, data)
    ctrl = fit_controller(cfg, system, backup, train_data)
    fit_time = time.perf_counter() - t0
    metrics = {"train_trajectories": int(train_data.n_trajectories), "fit_time_s": fit_time,
               **validate_controller(ctrl, val_data)}
    ctrl.meta["train_metrics"] = metrics
    ctrl.save(run_dir / "controller.pt")
    (run_dir / "train_metrics.json").write_text(json.dumps(metrics, indent=2))
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                writer.add_scalar(f"train/{k}", v)
    log.info("controller written to %s", run_dir / "controller.pt")
    return metrics


# ---- evaluation -----------------------------------------------------------------------------------------
def make_filter(cfg: DictConfig, ctrl: Controller, obstacles) -> RobustCBFFilter:
    f = cfg.filter
    return RobustCBFFilter(ctrl, obstacles, alpha=float(f.alpha), sample_margin=f.sample_margin,
                           slack_cost=float(f.slack_cost), slack_tol=float(f.slack_tol), robust=bool(f.robust),
                           ood=str(f.ood), backend=str(f.backend), deadline=f.get("deadline"))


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
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        from hydra.utils import to_absolute_path

        ckpt = to_absolute_path(str(cfg.checkpoint))
    except ValueError:
        ckpt = str(cfg.checkpoint)
    ctrl = load_controller(ckpt)
    if ctrl.system.name != cfg.system.name:
        raise ValueError(f"checkpoint: trained for system {ctrl.system.name!r}, config asks for {cfg.system.name!r}")
    roll, metrics, obstacles, _ = run_scenario(cfg, ctrl)
    metrics = {"scenario": str(cfg.scenario.name), "checkpoint": ckpt, **metrics}
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    np.savez(run_dir / "rollout.npz", t=roll.t, x=roll.x, u=roll.u, u_nominal=roll.u_nominal, x_fine=roll.x_fine,
             fallback=roll.fallback, predictions=roll.predictions, bounds=roll.bounds,
             obstacles=np.array([[o.cx, o.cy, o.r] for o in obstacles]).reshape(-1, 3))
    fig = plot_path(roll, obstacles, start=list(cfg.scenario.start), goal=list(cfg.scenario.goal),
                    title=f"{cfg.scenario.name}: robust Koopman CBF filter")
    fig.savefig(run_dir / "path.png", dpi=130)
    if writer is not None:
        writer.add_text("config", "```\n" + OmegaConf.to_yaml(cfg) + "\n```")
        writer.add_figure("charts/path", fig)
        hmin = _per_step_min_barrier(roll, obstacles)
        for i in range(roll.u.shape[0]):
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
