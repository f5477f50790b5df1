"""Shared builders for the pipeline-level tests (imported by test modules; fixtures stay module-scoped)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO.parent / "shared" / "reference-data" / "koopman-cbf"
SMALL = ["progress=false", "logger=none", "data.n_trajectories=200"]


def small_cfg(*overrides: str):
    from kcbf.config import load_config

    return load_config([*SMALL, *overrides])


def train_small(run_dir: Path, *overrides: str):
    from kcbf import pipeline

    cfg = small_cfg(*overrides)
    metrics = pipeline.train(cfg, run_dir)
    return run_dir / "controller.pt", metrics
