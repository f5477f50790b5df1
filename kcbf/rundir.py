"""Run folders that never mix runs.

A train, eval or Monte Carlo run refuses a folder that already holds outputs of an earlier run (a dataset of
one seed beside a controller of another is worse than no result). ``overwrite=true`` deletes those outputs
first, and only those: Hydra's own ``.hydra/`` folder and ``*.log`` files (written before our code runs) and
anything else stay.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path

from kcbf._io import is_temp_file

log = logging.getLogger(__name__)

OUTPUT_FILES = ("controller.pt", "dataset.npz", "train_metrics.json", "metrics.json", "rollout*.npz",
                "summary.json", "summary.md", "episodes.jsonl", "*.png", "*.gif")
"""Glob patterns of the files a run writes into its folder."""
OUTPUT_DIRS = ("trainer", "train", "tb")
"""Folders a run writes: trainer checkpoints, an eval's own training (no checkpoint given), TensorBoard."""


def run_outputs(run_dir: str | Path, keep: Iterable[str] = ()) -> list[Path]:
    """Outputs of our runs in `run_dir` (sorted), temporary files of interrupted writes included; the names in
    `keep` are left out."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    keep = set(keep)
    found = {p for pat in OUTPUT_FILES for p in run_dir.glob(pat) if p.is_file()}
    found |= {run_dir / d for d in OUTPUT_DIRS if (run_dir / d).exists()}
    found |= {p for p in run_dir.iterdir() if p.is_file() and is_temp_file(p)}
    return sorted(p for p in found if p.name not in keep)


def prepare_run_dir(run_dir: str | Path, overwrite: bool = False,
                    inputs: Mapping[str, str | Path | None] | None = None, keep: Iterable[str] = ()) -> Path:
    """Create `run_dir`, or check that it holds no output of an earlier run.

    Args:
        run_dir: the run folder.
        overwrite: delete the outputs found (see `run_outputs`) instead of refusing.
        inputs: {config key: path} of files the run reads (checkpoint, data.path); deleting one is refused.
        keep: names of outputs that belong to this run and stay (e.g. ``trainer`` when resuming).

    Returns:
        The run folder.

    Raises:
        ValueError: naming the folder, the outputs found and the fix, when the folder holds outputs and
            `overwrite` is false, or when an input lies among them.
    """
    run_dir = Path(run_dir)
    found = run_outputs(run_dir, keep)
    if found and not overwrite:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in found)
        raise ValueError(
            f"run folder {run_dir} already holds outputs of an earlier run ({names}); pass overwrite=true to "
            f"delete them first, or another hydra.run.dir")
    _refuse_deleting_inputs(found, inputs or {})
    for p in found:
        log.info("overwrite=true: removing %s", p)
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _refuse_deleting_inputs(found: list[Path], inputs: Mapping[str, str | Path | None]) -> None:
    for key, path in inputs.items():
        if path is None:
            continue
        target = Path(path).resolve()
        for p in found:
            p = p.resolve()
            if target == p or p in target.parents:
                raise ValueError(
                    f"{key}: {path} lies among the outputs overwrite=true would delete ({p}); copy it out of "
                    f"the run folder, or pick another hydra.run.dir")
