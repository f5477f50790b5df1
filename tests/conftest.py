"""Shared, cheap fixtures for the kcbf tests (float64 everywhere)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

# The authors' reference data live beside the clone: <clone>/../shared/reference-data/koopman-cbf/
REF_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "reference-data" / "koopman-cbf"


def pytest_configure(config):
    # The tests run thousands of tiny tensor ops; on a small shared machine intra-op threads only add
    # contention (measured: the whole dynamics/dictionary/EDMD/bound set 11 s single-threaded vs 25-38 s with
    # 2 threads on 2 busy cores). Results do not depend on it.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def ref_dir() -> Path:
    """Directory of the authors' .mat files; skips the test when it is absent."""
    if not (REF_DIR / "dubin_train_data.mat").is_file():
        pytest.skip(f"reference data not found at {REF_DIR}")
    return REF_DIR
