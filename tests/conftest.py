"""Shared, cheap fixtures for the kcbf tests (float64 everywhere)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from kcbf.reference_data import DATA_DIR

# The authors' reference data ship inside the package (kcbf/reference_data/koopman-cbf/, in a clone and in an
# installed wheel alike): a test that needs a file and finds it missing fails, it never skips.
REF_DIR = DATA_DIR / "koopman-cbf"


def pytest_configure(config):
    # The tests run thousands of tiny tensor ops; on a small shared machine intra-op threads only add
    # contention (measured: the whole dynamics/dictionary/EDMD/bound set 11 s single-threaded vs 25-38 s with
    # 2 threads on 2 busy cores). Results do not depend on it.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def ref_dir() -> Path:
    """Directory of the authors' .mat files (kcbf/reference_data/koopman-cbf/)."""
    return REF_DIR


@pytest.fixture(scope="session")
def small_dubins_checkpoint(tmp_path_factory) -> Path:
    """One small Dubins checkpoint (`_helpers.train_small`) for the modules that only read it."""
    from _helpers import train_small

    path, _ = train_small(tmp_path_factory.mktemp("small_dubins"))
    return path
