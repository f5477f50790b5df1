"""Evaluation: checkpoint -> filter -> closed loop -> metrics, for any scenario plug-in; and Monte Carlo over
any of them (`monte_carlo`)."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from kcbf._io import write_json, write_jsonl, write_text
from kcbf.config_checks import number
from kcbf.export import Controller
from kcbf.pipeline.common import config_text, data_inputs, prepare_run, user_path
from kcbf.pipeline.scenarios import Episode, Scenario, make_scenario
from kcbf.pipeline.world import load_checked_controller, make_world

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

log = logging.getLogger(__name__)


def _setup(cfg: DictConfig, run_dir: str | Path):
    """Scenario, world and run folder, all checked before any work; training checks too when the scenario
    trains its own controller (no checkpoint given)."""
    from kcbf.pipeline.training import check_training

    scenario = make_scenario(cfg)
    world, _ = make_world(cfg)
    scenario.check(world)
    scenario.filter_class(cfg.filter)
    if cfg.get("checkpoint") is None:
        if not scenario.trains_without_checkpoint:
            raise ValueError("checkpoint: pass checkpoint=PATH/controller.pt (written by train.py)")
        check_training(cfg)
        run_dir = prepare_run(cfg, run_dir, data_inputs(cfg))
    else:
        run_dir = prepare_run(cfg, run_dir, {"checkpoint": user_path(cfg.checkpoint)})
    return scenario, world, run_dir


def controller_for(cfg: DictConfig, run_dir: Path, world=None) -> tuple[Controller, str]:
    """The checkpoint of `cfg.checkpoint`, checked against the configured world; when it is null, one trained
    with this same config into `run_dir/train` (the scenarios that allow it)."""
    from kcbf.pipeline.training import train

    if cfg.get("checkpoint") is None:
        log.info("checkpoint=null: training a controller with this config into %s", run_dir / "train")
        train(cfg, run_dir / "train")
        ckpt = str(run_dir / "train" / "controller.pt")
    else:
        ckpt = user_path(cfg.checkpoint)
    return load_checked_controller(cfg, ckpt, world), ckpt


def episode(
    cfg: DictConfig,
    ctrl: Controller,
    filtered: bool = True,
    variant: Any = None,
    rng: np.random.Generator | None = None,
    noise: dict | None = None,
    record: bool = True,
) -> Episode:
    """One episode of the configured scenario with a controller, nothing written (notebooks, tests).

    Args:
        cfg: the composed config (`cfg.scenario`, `cfg.filter`, the world).
        ctrl: the controller (`kcbf.load_controller`).
        filtered: run the filter of `cfg.filter`; False: the legacy controller alone.
        variant: one of the scenario's `variants()` (None: the first).
        rng: the generator of the scenario's random draws (None: seeded with `cfg.seed`).
        noise: start perturbations (`mc.start_noise`), or None.
        record: keep the rollout arrays (False: metrics only, as in Monte Carlo runs).

    Returns:
        The `Episode`: flat metrics, rollout arrays, the simulator's rollout.
    """
    scenario = make_scenario(cfg)
    world, _ = make_world(cfg)
    scenario.check(world)
    variant = scenario.variants()[0] if variant is None else variant
    filt = scenario.build_filter(ctrl, world, cfg.filter, variant) if filtered else None
    rng = np.random.default_rng(int(cfg.seed)) if rng is None else rng
    return scenario.run(
        ctrl,
        world,
        filt,
        variant,
        rng=rng,
        noise=noise,
        record=record,
        progress=bool(cfg.get("progress", False)),
    )


def evaluate(cfg: DictConfig, run_dir: str | Path = ".", writer: SummaryWriter | None = None) -> dict:
    """Run the scenario of `cfg.scenario` with the filter of `cfg.filter` on the checkpoint (`eval.py`).

    Writes `metrics.json` (flat; one entry per variant under "variants" when the scenario runs several), its
    rollout file(s) and figures into `run_dir`. Without `cfg.checkpoint` a scenario that allows it trains a
    controller with the same config into `run_dir/train` first.

    Args:
        cfg: the composed config.
        run_dir: the run folder; it must hold no outputs of an earlier run (`overwrite=true` deletes them).
        writer: a TensorBoard `SummaryWriter` (or None): the scenario's figures and the config.

    Returns:
        The metrics, as written to `metrics.json`.

    Raises:
        ValueError: a config, checkpoint or run folder that does not fit (naming the key), before any work.
    """
    scenario, world, run_dir = _setup(cfg, run_dir)
    ctrl, ckpt = controller_for(cfg, run_dir, world)
    progress = bool(cfg.get("progress", True))
    episodes = {}
    for v in scenario.variants():
        filt = scenario.build_filter(ctrl, world, cfg.filter, v)
        episodes[v] = scenario.run(
            ctrl, world, filt, v, rng=np.random.default_rng(int(cfg.seed)), progress=progress
        )
        if v is not None:
            log.info("%s variant %s: %s", scenario.name, v, _brief(episodes[v].metrics))
    if len(episodes) == 1:
        metrics = {"scenario": scenario.name, "checkpoint": ckpt, **next(iter(episodes.values())).metrics}
    else:
        metrics = {
            "scenario": scenario.name,
            "checkpoint": ckpt,
            "variants": {str(v): ep.metrics for v, ep in episodes.items()},
        }
    write_json(run_dir / "metrics.json", metrics)
    scenario.write(run_dir, episodes, writer)
    if writer is not None:
        writer.add_text("config", config_text(cfg))
    return metrics


def objective(cfg: DictConfig, metrics: dict) -> float:
    """The number a sweeper optimises for an evaluation's metrics.

    Args:
        cfg: the composed config (its scenario).
        metrics: what `evaluate` returned.

    Returns:
        The scenario's objective (the worst over variants).
    """
    scenario = make_scenario(cfg)
    if "variants" in metrics:
        return min(scenario.objective(m) for m in metrics["variants"].values())
    return scenario.objective(metrics)


def _brief(m: dict) -> str:
    keys = (
        "collisions",
        "all_landed",
        "goal_reached",
        "max_impact_speed_m_s",
        "min_pairwise_distance_m",
        "min_obstacle_distance_m",
        "min_ground_barrier",
        "fallback_steps",
    )
    return ", ".join(f"{k} {m[k]:.4g}" if isinstance(m[k], float) else f"{k} {m[k]}" for k in keys if k in m)


def monte_carlo(
    cfg: DictConfig,
    run_dir: str | Path = ".",
    episodes: int | None = None,
    writer: SummaryWriter | None = None,
) -> dict:
    """E seeded episodes of the scenario with the filter on (`montecarlo.py`).

    Episode e draws its start perturbation (``mc.start_noise``) with seed (cfg.seed, e). Writes
    `episodes.jsonl` (one metrics dict per episode), `summary.json`, `summary.md` and the scenario's figures
    into `run_dir`.

    Args:
        cfg: the composed config.
        run_dir: the run folder (as in `evaluate`).
        episodes: E (None: `mc.episodes`).
        writer: a TensorBoard `SummaryWriter` (or None): per-episode scalars, the summary table, the config.

    Returns:
        The summary (collision rate, completion rate, distance distributions, wall time).

    Raises:
        ValueError: E < 1, a scenario with several variants, or what `evaluate` refuses.
    """
    from tqdm.auto import tqdm

    E = int(episodes) if episodes is not None else number(cfg, "mc.episodes", integer=True)
    if E < 1:
        raise ValueError(f"mc.episodes: must be >= 1, got {E}")
    scenario, world, run_dir = _setup(cfg, run_dir)
    (variant, *more) = scenario.variants()
    if more:
        raise ValueError(f"scenario.variant: a Monte Carlo run takes one variant, got {scenario.variants()}")
    ctrl, ckpt = controller_for(cfg, run_dir, world)
    noise = OmegaConf.to_container(cfg.mc.start_noise, resolve=True)
    rows, worst = [], None
    t0 = time.perf_counter()
    for e in tqdm(range(E), desc="monte carlo", disable=not bool(cfg.get("progress", True)), unit="episode"):
        filt = scenario.build_filter(ctrl, world, cfg.filter, variant)
        ep = scenario.run(
            ctrl,
            world,
            filt,
            variant,
            rng=np.random.default_rng([int(cfg.seed), e]),
            noise=noise,
            record=False,
        )
        m = {"episode": e, "seed": [int(cfg.seed), e], **ep.metrics}
        rows.append(m)
        if worst is None or scenario.mc_key(m) < scenario.mc_key(worst[1].metrics):
            worst = (e, ep)
        if writer is not None:
            for k in (
                "min_pairwise_distance_m",
                "min_obstacle_distance_m",
                "collisions",
                "completion_rate",
                "control_step_ms_median",
                "fallback_steps",
            ):
                val = m.get(k)
                if isinstance(val, (int, float)) and np.isfinite(float(val)):
                    writer.add_scalar(f"mc/{k}", float(val), e)
    write_jsonl(run_dir / "episodes.jsonl", rows)  # all episodes or none: no half-written file
    summary = {
        "scenario": scenario.name,
        "checkpoint": ckpt,
        "episodes": E,
        "start_noise": noise,
        "seed": int(cfg.seed),
        "alpha": rows[0].get("alpha"),
        **scenario.summarize(rows),
        "wall_time_s": time.perf_counter() - t0,
    }
    write_json(run_dir / "summary.json", summary)
    write_text(run_dir / "summary.md", scenario.summary_table(summary) + "\n")
    scenario.write_monte_carlo(run_dir, rows, worst)
    if writer is not None:
        writer.add_text("config", config_text(cfg))
        writer.add_text("mc/summary", scenario.summary_table(summary))
    return summary


def summary_table(cfg: DictConfig, summary: dict) -> str:
    """The scenario's markdown rendering of a Monte Carlo summary (`Scenario.summary_table`)."""
    scenario: Scenario = make_scenario(cfg)
    return scenario.summary_table(summary)
