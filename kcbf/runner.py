"""Glue between the Hydra entry scripts and `kcbf.pipeline`: run folder, TensorBoard writer, summary."""

from __future__ import annotations

import logging
import math
from pathlib import Path

from omegaconf import DictConfig

from kcbf import pipeline, pipeline_landing

log = logging.getLogger("kcbf")


def _run_dir() -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path.cwd()


class LazyWriter:
    """A TensorBoard `SummaryWriter` made on first use: it creates `<run>/tb` only after the pipeline has
    checked the run folder (and, with overwrite=true, removed the previous run's `tb`)."""

    def __init__(self, log_dir: Path):
        self._log_dir = log_dir
        self._writer = None

    def __getattr__(self, name: str):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self._log_dir))
        return getattr(self._writer, name)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def run(task: str, cfg: DictConfig) -> float:
    """task 'train', 'eval' or 'montecarlo'. Returns the number a sweeper would optimise (held-out k-step
    error for training, minimum true barrier for evaluation, minimum pairwise distance for a swarm
    evaluation, collision rate for a Monte Carlo run). A scenario with `type: swarm` is evaluated with the
    decentralised multi-agent filter."""
    run_dir = _run_dir()
    writer = LazyWriter(run_dir / "tb") if cfg.logger.enabled else None
    try:
        if task == "train" and pipeline_landing.is_landing(cfg):
            metrics = pipeline_landing.train_landing(cfg, run_dir, writer)
            value = metrics["margin"]["regions"][next(iter(metrics["margin"]["regions"]))]["q"]
        elif task == "train":
            metrics = pipeline.train(cfg, run_dir, writer)
            value = metrics["val_err_mean_m"]
        elif task == "eval" and pipeline_landing.is_landing(cfg):
            metrics = pipeline_landing.evaluate_landing(cfg, run_dir, writer)
            value = min(m["min_ground_barrier"] for m in metrics["variants"].values())
            print("\n" + pipeline_landing.landing_summary(metrics))
        elif task == "eval" and pipeline.is_swarm(cfg):
            metrics = pipeline.evaluate_swarm(cfg, run_dir, writer)
            value = metrics.get("min_pairwise_distance_m", metrics.get("min_obstacle_distance_m", math.nan))
        elif task == "eval":
            metrics = pipeline.evaluate(cfg, run_dir, writer)
            value = metrics.get("min_true_barrier", math.nan)
        elif task == "montecarlo":
            metrics = pipeline.monte_carlo(cfg, run_dir, writer=writer)
            value = metrics["collision_rate"]
            print("\n" + pipeline.format_mc_summary(metrics))
        else:
            raise ValueError(f"task: unknown task {task!r}")
    finally:
        if writer is not None:
            writer.close()
    print(f"\n{task} results ({run_dir}):\n" + pipeline.format_table(
        {k: v for k, v in metrics.items() if not isinstance(v, dict)}))
    return float(value)
