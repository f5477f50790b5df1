"""Small helpers every stage of the pipeline shares: paths from the command line, run folders, metrics."""

from __future__ import annotations

import math
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from kcbf.config_checks import flag
from kcbf.rundir import prepare_run_dir


def user_path(path: str | os.PathLike) -> str:
    """A path from the command line, made absolute.

    Args:
        path: relative to where the user started the run (Hydra's original working directory; the current one
            when Hydra is not running, e.g. in tests), or absolute.

    Returns:
        The absolute path.
    """
    try:
        from hydra.utils import to_absolute_path

        return to_absolute_path(str(path))
    except ValueError:  # Hydra not initialised
        return str(path)


def prepare_run(
    cfg: DictConfig, run_dir: str | Path, inputs: dict | None = None, keep: tuple[str, ...] = ()
) -> Path:
    """`kcbf.rundir.prepare_run_dir` with the config's `overwrite`: refuse a run folder holding outputs of an
    earlier run, or (overwrite=true) delete them. `inputs`: {key: path} the run reads (never deleted)."""
    return prepare_run_dir(run_dir, flag(cfg, "overwrite"), inputs or {}, keep)


def data_inputs(cfg: DictConfig) -> dict:
    """{"data.path": the recorded data the run reads, or None}."""
    return {"data.path": None if cfg.data.path is None else user_path(cfg.data.path)}


def scalars(metrics: dict) -> dict:
    """The finite int / float entries of a metrics dict (what TensorBoard's scalars take)."""
    return {
        k: v
        for k, v in metrics.items()
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    }


def config_text(cfg: DictConfig) -> str:
    """The composed config as a markdown code block (TensorBoard's text panel)."""
    return "```\n" + OmegaConf.to_yaml(cfg) + "\n```"


def format_table(metrics: dict) -> str:
    """A markdown table of metrics.

    Args:
        metrics: {name: value}; floats are written with 4 significant digits.

    Returns:
        The table, one row per metric.
    """
    rows = ["| metric | value |", "|---|---|"]
    for k, v in metrics.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        rows.append(f"| {k} | {v} |")
    return "\n".join(rows)
