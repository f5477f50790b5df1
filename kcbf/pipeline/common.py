"""Small helpers every stage of the pipeline shares: paths from the command line, run folders, metrics."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from kcbf.config_checks import flag
from kcbf.rundir import prepare_run_dir

log = logging.getLogger(__name__)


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


def data_file(path: str | os.PathLike) -> str:
    """The recorded-data file `data.path` names, made absolute.

    An absolute path is taken as it is (the loader says if it is missing). A relative one is looked up where
    the user started the run (`user_path`) and, if it is not there, among the files shipped in
    ``kcbf/reference_data`` (``<path>`` or ``<source>/<path>``, e.g. ``uav_ge_train_data.mat`` is
    ``koopman-cbf/uav_ge_train_data.mat``), so the authors' file names work from any folder.

    Args:
        path: the value of `data.path`.

    Returns:
        The absolute path of the file.

    Raises:
        FileNotFoundError: a relative path found in neither place, naming `data.path` and both places.
    """
    from kcbf.reference_data import DATA_DIR

    if Path(path).is_absolute():
        return str(path)
    here = Path(user_path(path))
    if here.is_file():
        return str(here)
    shipped = [DATA_DIR / path] + [d / path for d in sorted(DATA_DIR.iterdir()) if d.is_dir()]
    for cand in shipped:
        if cand.resolve().is_relative_to(DATA_DIR) and cand.is_file():
            log.info("data.path: %s is not in %s; using the shipped %s", path, here.parent, cand)
            return str(cand)
    raise FileNotFoundError(
        f"data.path: {str(path)!r} is neither in the folder the run was started from ({here} does not exist)"
        f" nor among the data shipped with kcbf ({DATA_DIR}/<source>/{path} does not exist for any "
        f"source); give an absolute path or one relative to where you start the run"
    )


def data_inputs(cfg: DictConfig) -> dict:
    """{"data.path": the recorded data the run reads (`data_file`), or None}."""
    return {"data.path": None if cfg.data.path is None else data_file(cfg.data.path)}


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
