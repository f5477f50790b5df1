"""Glue between the Hydra entry points (train.py, eval.py, montecarlo.py; the kcbf-* console scripts) and the
pipeline: the command line's overrides, the run folder, the TensorBoard writer with the run's hyperparameters
and final metrics (its HParams view), the results table logged (logger "kcbf": the console and Hydra's
`<run>/<task>.log`)."""

from __future__ import annotations

import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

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


# the config groups whose scalar options are a run's hyperparameters, by task (besides the top-level scalars,
# the system and the backup); an evaluation of a checkpoint names it instead of the config's training
# groups, which need not be the ones it was trained with
TRAIN_GROUPS = ("data", "dictionary", "edmd", "bound", "margin")
EVAL_GROUPS = ("filter", "scenario")
TOP_LEVEL = ("seed", "horizon", "device", "predict_frame", "checkpoint")


def _flat_scalars(node: Any, prefix: str) -> dict[str, bool | int | float | str]:
    """The scalar leaves (bool, int, float, str; not None, not lists) of a plain config tree, dotted keys."""
    if isinstance(node, dict):
        out: dict = {}
        for k, v in node.items():
            out.update(_flat_scalars(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node} if isinstance(node, bool | int | float | str) else {}


def hparams(task: str, cfg: DictConfig) -> dict[str, bool | int | float | str]:
    """The run's hyperparameters for TensorBoard's HParams view: a flat selection of the composed config.

    Args:
        task: "train", "eval" or "montecarlo".
        cfg: the composed config.

    Returns:
        {dotted key: scalar}: the top-level scalars (seed, horizon, ...), the system's and the backup's
        options and classes, and the scalar options of the groups the task uses: the training groups (data,
        dictionary, edmd, bound, margin; trainer for learned dictionaries) when the run fits a model, the
        filter and scenario for an evaluation (and mc for a Monte Carlo run).
    """
    from kcbf.pipeline.fit import fit_kind

    groups = ["system", "backup"]
    trains = task == "train" or cfg.get("checkpoint") is None
    if trains:
        groups += [*TRAIN_GROUPS, *(["trainer"] if fit_kind(cfg) == "learned" else [])]
    if task != "train":
        groups += [*EVAL_GROUPS, *(["mc"] if task == "montecarlo" else [])]
    out: dict = {"task": task}
    for key in TOP_LEVEL:
        out.update(_flat_scalars(cfg.get(key), key))
    for group in groups:
        node = cfg.get(group)
        if node is not None:
            out.update(_flat_scalars(OmegaConf.to_container(node, resolve=True), group))
    return out


def final_metrics(metrics: dict, prefix: str = "hparam") -> dict[str, float]:
    """The finite numbers among a run's metrics (nested dicts flattened: `a/b`), as TensorBoard scalars.

    Args:
        metrics: what train / evaluate / monte_carlo returned.
        prefix: the tag prefix, kept apart from the run's other scalars (add_hparams shows a metric's last
            value of that tag).

    Returns:
        {"<prefix>/<key>": value}; flags count as 0 / 1.
    """
    out: dict[str, float] = {}
    for k, v in metrics.items():
        key = f"{prefix}/{k}"
        if isinstance(v, dict):
            out.update(final_metrics(v, key))
        elif isinstance(v, bool | int | float) and math.isfinite(v):
            out[key] = float(v)
    return out


class LazyWriter:
    """A TensorBoard `SummaryWriter` made on first use: it creates `<run>/tb` only after the pipeline has
    checked the run folder (and, with overwrite=true, removed the previous run's `tb`).

    Args:
        log_dir: the folder of the event files.
    """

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
    """Run a task on the Hydra config (what train.py, eval.py and montecarlo.py call).

    The results table is logged at INFO (logger "kcbf"); with `logger=tensorboard` the run's `tb/` folder
    also gets its hyperparameters (`hparams`) and final metrics (`final_metrics`) for TensorBoard's HParams
    view.

    Args:
        task: "train", "eval" or "montecarlo".
        cfg: the composed config.

    Returns:
        The number a sweeper would optimise: the held-out mean k-step error for training (NaN without
        held-out data), the scenario's objective for an evaluation (e.g. the minimum true barrier), the
        collision rate for a Monte Carlo run.

    Raises:
        ValueError: an unknown task, or what the task refuses.
    """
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
            log.info("%s summary:\n%s", task, summary_table(cfg, metrics))
        else:
            raise ValueError(f"task: unknown task {task!r}")
        if writer is not None:  # run_name=".": into tb/ itself, not a sub-run folder
            writer.add_hparams(hparams(task, cfg), final_metrics(metrics), run_name=".")
    finally:
        if writer is not None:
            writer.close()
    rows = metrics.get("variants", {"": metrics})
    for name, m in rows.items():
        table = format_table({k: v for k, v in m.items() if not isinstance(v, (dict, list))})
        log.info("%s results%s (%s):\n%s", task, f" variant {name}" if name else "", run_dir, table)
    return float(value)
