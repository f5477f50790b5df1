"""Dataset storage and the importer for recorded trajectories."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from kcbf.backup import BrakeAndTurn
from kcbf.data import TrajectoryDataset, collect_backup_data, load_dataset, load_mat_trajectories
from kcbf.systems import DubinsCar


def _small(seed=0):
    s = DubinsCar()
    return collect_backup_data(
        s, BrakeAndTurn(s), [-1, -1, 0, 0], [1, 1, 0.15, 6.28], 12, 20, 0.1, 0.02, seed=seed, progress=False
    )


def test_npz_round_trip_and_metadata(tmp_path):
    ds = _small()
    ds.save(tmp_path / "d.npz")
    back = load_dataset(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.x, ds.x)
    assert (
        back.Ts == 0.1
        and back.meta["ts"] == 0.02
        and back.meta["seed"] == 0
        and back.meta["system"] == "dubins"
    )
    assert back.meta["omega_hi"][2] == 0.15


def test_same_seed_same_data_bit_identical():
    np.testing.assert_array_equal(_small(5).x, _small(5).x)
    assert not np.array_equal(_small(5).x, _small(6).x)


def _write_mat(path, cells):
    arr = np.empty((1, len(cells)), dtype=object)
    for i, c in enumerate(cells):
        arr[0, i] = c
    scipy.io.savemat(path, {"X_train": arr})


def test_mat_import_ragged_lengths(tmp_path):
    rng = np.random.default_rng(0)
    _write_mat(tmp_path / "ok.mat", [rng.normal(size=(5, 4)), rng.normal(size=(8, 4))])
    ds = load_mat_trajectories(tmp_path / "ok.mat", Ts=0.1)
    assert ds.x.shape == (2, 8, 4) and list(ds.lengths) == [5, 8]
    X, Xp = ds.pairs()
    assert X.shape == (4 + 7, 4)
    assert np.isnan(ds.x[0, 5:]).all()


@pytest.mark.parametrize(
    "cells,match",
    [
        ([np.zeros((5, 4)), np.zeros((5, 3))], r"X_train\[1\]: has 3 columns"),
        ([np.zeros((5, 4)), np.zeros((5, 4)), np.full((5, 4), np.nan)], r"X_train\[2\]: contains NaN"),
        ([np.zeros((1, 4))], r"X_train\[0\]: has 1 samples"),
    ],
)
def test_mat_import_rejects_bad_trajectories(tmp_path, cells, match):
    _write_mat(tmp_path / "bad.mat", cells)
    with pytest.raises(ValueError, match=match):
        load_mat_trajectories(tmp_path / "bad.mat", Ts=0.1)


def test_mat_import_wrong_width_for_system(tmp_path):
    _write_mat(tmp_path / "w.mat", [np.zeros((5, 3))])
    with pytest.raises(ValueError, match="expected n = 4"):
        load_mat_trajectories(tmp_path / "w.mat", Ts=0.1, n=4)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="data.path"):
        load_dataset(tmp_path / "none.npz")
    (tmp_path / "x.csv").write_text("1,2")
    with pytest.raises(ValueError, match=".npz or .mat"):
        load_dataset(tmp_path / "x.csv")
    (tmp_path / "c.mat").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read"):
        load_dataset(tmp_path / "c.mat", Ts=0.1)


def test_dataset_validation():
    with pytest.raises(ValueError, match="trajectory 1 contains NaN"):
        TrajectoryDataset(np.stack([np.zeros((3, 2)), np.full((3, 2), np.nan)]), [3, 3], 0.1)
    with pytest.raises(ValueError, match="Ts"):
        TrajectoryDataset(np.zeros((1, 3, 2)), [3], -1.0)


def test_interrupted_save_leaves_no_file(tmp_path, monkeypatch):
    ds = _small()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        ds.save(tmp_path / "d.npz")
    assert list(tmp_path.iterdir()) == []
