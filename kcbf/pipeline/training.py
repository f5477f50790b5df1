"""The one training path, stages chosen by config:

    system, backup (plug-ins) -> data (box / collector / recorded) -> fit (closed form / gated / learned)
    -> prediction frame -> error bound (optional first-order term) -> optional statistical margins
    -> controller.pt, dataset.npz, train_metrics.json

The held-out check runs when ``data.val_fraction`` > 0; the configured scenario may add a check of its own
(`Scenario.train_report`, e.g. the landing's final descent)."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import DictConfig

from kcbf._io import write_json
from kcbf.config_checks import flag
from kcbf.pipeline.checks import check_config, check_split, check_trainer_config
from kcbf.pipeline.common import config_text, data_inputs, prepare_run, scalars
from kcbf.pipeline.data import check_data_config, get_data
from kcbf.pipeline.fit import (
    build_dictionary,
    calibrate_margins,
    fit_controller,
    fit_kind,
    learning_metrics,
    validate_controller,
)
from kcbf.pipeline.world import make_world, world_specs

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

    from kcbf.backup.base import BackupPolicy
    from kcbf.systems.base import ControlAffineSystem

log = logging.getLogger(__name__)


def check_training(cfg: DictConfig) -> tuple[ControlAffineSystem, BackupPolicy]:
    """Every check a training run makes before any work (config, world, data box, dictionary options).

    Args:
        cfg: the composed config.

    Returns:
        (system, backup), built from the config.

    Raises:
        ValueError: naming the config key that is wrong.
    """
    check_config(cfg)
    system, backup = make_world(cfg)
    check_data_config(cfg, system)
    learned = fit_kind(cfg) == "learned"
    if learned:
        check_trainer_config(cfg)
    if cfg.data.path is None:
        check_split(cfg, int(cfg.data.n_trajectories), learned)
    if cfg.data.get("Ts") is not None:
        build_dictionary(cfg, system, backup)  # a dry build: its options, and e.g. a backup loop without a
        # hyperbolic equilibrium for eigenfunctions, fail now rather than after the data
    return system, backup


def _resumed_outputs(cfg: DictConfig) -> tuple[str, ...]:
    """What a resumed training (trainer.resume=true, learned dictionaries) keeps of its folder."""
    resume = fit_kind(cfg) == "learned" and flag(cfg, "trainer.resume")
    return ("trainer", "tb") if resume else ()


def _closed_loop_recalibration(cfg: DictConfig, ctrl, world, cal) -> dict:
    """`margin.closed_loop`: run filtered episodes of the configured scenario with the first calibration,
    simulate backup windows from the states they visited, and calibrate the margins again on the on-policy
    windows plus these (or these only: `replace`). The calibration distribution then contains the filtered
    closed loop, where the margins are used (`kcbf.pipeline.coverage.closed_loop_windows`).

    `passes` (default 1): repeat with new episodes under the margins the last pass gave (other starts each
    pass), each pass calibrating on its own episodes' windows (plus the on-policy ones unless `replace`):
    the margins and the closed loop they were calibrated on come closer (a fixed-point iteration, not
    shown to converge; the returned info is the last pass's, with the q of every pass in "q_per_pass")."""
    from kcbf.pipeline.coverage import closed_loop_windows

    cl = cfg.margin.closed_loop
    passes = int(cl.get("passes", 1))
    if passes < 1:
        raise ValueError(f"margin.closed_loop.passes: expected an integer >= 1, got {cl.get('passes')}")
    replace = bool(cl.get("replace", False))
    t0 = time.perf_counter()
    q_per_pass = []
    for p in range(passes):
        wins, ep, info = closed_loop_windows(
            cfg, ctrl, world, int(cl.episodes), int(cfg.seed) + int(cl.get("seed_offset", 104729)) + 7 * p,
            int(cl.get("states_per_episode", 400)), variant=cl.get("variant", 3),
            start_xy=float(cl.get("start_xy", 0.05)), start_z=float(cl.get("start_z", 0.2)),
            progress=bool(cfg.get("progress", True)), certified_only=bool(cl.get("certified_only", False)))
        # one group per window (every visited state its own backup trajectory), or per episode (exact
        # exchangeability, as many windows per region as episodes)
        group = ep if bool(cl.get("one_per_episode", False)) else np.arange(ep.size)
        ctrl.margin = calibrate_margins(cfg, ctrl, cal, extra=(wins, group), replace=replace)
        q_per_pass.append([float(q) for q in ctrl.margin.q])
        log.info("margin.closed_loop pass %d of %d: %d windows from %d episodes (%d landed)", p + 1, passes,
                 info["windows"], info["episodes"], info["landed"])
    info["passes"] = passes
    info["q_per_pass"] = q_per_pass
    info["time_s"] = time.perf_counter() - t0
    log.info("margin.closed_loop: %d windows from %d episodes, recalibrated in %.0f s", info["windows"],
             info["episodes"], info["time_s"])
    return info


def train(cfg: DictConfig, run_dir: str | Path = ".", writer: SummaryWriter | None = None) -> dict:
    """Collect or load data, fit the model, its bound and (with ``margin``) the conformal margins.

    What `train.py` runs.
    Writes `controller.pt`, then `dataset.npz` and `train_metrics.json` into `run_dir` (a failed run leaves
    no dataset that claims to be the run's).

    Args:
        cfg: the composed config.
        run_dir: the run folder; it must hold no outputs of an earlier run (`overwrite=true` deletes them).
        writer: a TensorBoard `SummaryWriter` (or None): training curves, final metrics, the config.

    Returns:
        The metrics, as written to `train_metrics.json` (held-out k-step error, bound coverage and size,
        rho(A), timings, ...).

    Raises:
        ValueError: a config or run folder that does not fit (naming the key), before any work.
    """
    from kcbf.pipeline.scenarios import reporting_scenario

    system, backup = check_training(cfg)
    scenario = reporting_scenario(cfg)
    if cfg.get("threads") is not None:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    run_dir = prepare_run(cfg, run_dir, data_inputs(cfg), keep=_resumed_outputs(cfg))
    t0 = time.perf_counter()
    data = get_data(cfg, system, backup)
    if cfg.data.path is not None:
        check_split(cfg, data.n_trajectories, fit_kind(cfg) == "learned", f"in data.path {cfg.data.path}")
    vf = float(cfg.data.val_fraction)
    train_data, val_data = data.split(1 - vf, seed=int(cfg.seed)) if vf > 0 else (data, None)
    t_fit = time.perf_counter()
    ctrl = fit_controller(
        cfg,
        system,
        backup,
        train_data,
        writer=writer,
        run_dir=run_dir,
        components=world_specs(cfg, system, backup),
    )
    metrics = {
        "train_trajectories": int(train_data.n_trajectories),
        "fit_time_s": time.perf_counter() - t0,
        "anchors": int(ctrl.bound.anchors.shape[0]),
    }
    if cfg.get("margin") is not None:
        t_m = time.perf_counter()
        n_cal = max(2, round(float(cfg.margin.calibration_scale) * int(cfg.data.n_trajectories)))
        cal = get_data(cfg, system, backup, seed=int(cfg.seed) + 7919, n_trajectories=n_cal)
        ctrl.margin = calibrate_margins(cfg, ctrl, cal)
        cl = cfg.margin.get("closed_loop")
        if cl is not None and int(cl.get("episodes", 0)) > 0:
            metrics["margin_closed_loop"] = _closed_loop_recalibration(cfg, ctrl, system, cal)
        metrics.update(
            {
                "calibration_trajectories": int(cal.n_trajectories),
                "time_margin_s": time.perf_counter() - t_m,
                "margin": ctrl.margin.summary(),
            }
        )
    if val_data is not None:
        metrics.update(validate_controller(ctrl, val_data))
    metrics.update(learning_metrics(cfg, ctrl, train_data, t_fit))
    metrics["gains_certified"] = ctrl.bound.gains_certified
    metrics["certificate"] = ctrl.bound.kind  # certified | pac | estimated (kcbf.bounds.kinds)
    metrics["certificate_strongest"] = ctrl.bound.best_kind  # pac inside a bound.pac_check box, else the same
    metrics["certificate_assumptions"] = dict(ctrl.bound.assumptions)
    ctrl.meta["train_metrics"] = dict(metrics)
    ctrl.save(run_dir / "controller.pt")
    report = scenario.train_report(ctrl, system, int(cfg.seed)) if scenario is not None else None
    if report is not None:
        metrics[scenario.report_name] = report
    data.save(run_dir / "dataset.npz")
    write_json(run_dir / "train_metrics.json", metrics)
    if writer is not None:
        writer.add_text("config", config_text(cfg))
        for k, v in scalars(metrics).items():
            writer.add_scalar(f"train/{k}", v)
    log.info("controller written to %s", run_dir / "controller.pt")
    return metrics
