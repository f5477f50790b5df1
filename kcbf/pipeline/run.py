"""Glue between the Hydra entry points (train.py, eval.py, montecarlo.py; the kcbf-* console scripts) and the
pipeline: the command line's overrides, the run folder, the TensorBoard writer, the summary printed."""

from __future__ import annotations

import logging
import math
import os
import sys
from pathlib import Path

from omegaconf import DictConfig

from kcbf.pipeline.common import format_table
from kcbf.pipeline.plugins import apply_overrides

log = logging.getLogger("kcbf")


def _hydra_run() -> tuple[Path, list[str]]:
    """The run folder and the command line's overrides of the running Hydra job (cwd and none without)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        hc = HydraConfig.get()
        return Path(hc.runtime.output_dir), list(hc.overrides.task)
    except ValueError:
        return Path.cwd(), []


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
    """task "train", "eval" or "montecarlo" on the Hydra config `cfg`. Returns the number a sweeper would
    optimise: the held-out mean k-step error for training (NaN without held-out data), the scenario's
    objective for an evaluation (e.g. the minimum true barrier), the collision rate for a Monte Carlo run."""
    from kcbf.pipeline.evaluation import evaluate, monte_carlo, objective, summary_table
    from kcbf.pipeline.training import train

    run_dir, overrides = _hydra_run()
    if os.getcwd() not in sys.path:  # a user's module in the folder the run started from (cwd) is importable
        sys.path.insert(0, os.getcwd())
    apply_overrides(cfg, overrides)
    writer = LazyWriter(run_dir / "tb") if cfg.logger.enabled else None
    try:
        if task == "train":
            metrics = train(cfg, run_dir, writer)
            value = metrics.get("val_err_mean_m", math.nan)
        elif task == "eval":
            metrics = evaluate(cfg, run_dir, writer)
            value = objective(cfg, metrics)
        elif task == "montecarlo":
            metrics = monte_carlo(cfg, run_dir, writer=writer)
            value = metrics["collision_rate"]
            print("\n" + summary_table(cfg, metrics))
        else:
            raise ValueError(f"task: unknown task {task!r}")
    finally:
        if writer is not None:
            writer.close()
    rows = metrics.get("variants", {"": metrics})
    for name, m in rows.items():
        print(
            f"\n{task} results{' variant ' + name if name else ''} ({run_dir}):\n"
            + format_table({k: v for k, v in m.items() if not isinstance(v, (dict, list))})
        )
    return float(value)
