"""The authors' data shipped in the package (kcbf/reference_data/koopman-cbf/): every file is the one the
manifest names (size, sha256), the MIT notice travels with it, the wheel carries it, and configs find it
through ``${kcbf_data:...}`` from any working directory."""

from __future__ import annotations

import fnmatch
import hashlib
import json
import shutil
import subprocess
import sys
import tomllib

import pytest
from _helpers import REPO, small_cfg
from omegaconf import OmegaConf
from omegaconf.errors import InterpolationResolutionError

import kcbf.reference_data as refdata
from kcbf.reference_data import DATA_DIR, data_path, manifest, verify

SOURCE = DATA_DIR / "koopman-cbf"
EXPECTED = {  # the nine files of the authors' data/ folder the tests and configs use
    "dubin_learned_koopman.mat",
    "dubin_train_data.mat",
    "training_data_eul.mat",
    "uav_ge_learned_koopman.mat",
    "uav_ge_train_data.mat",
    "uav_gelambda_tuned.mat",
    "uav_lambda_tuned.mat",
    "uav_learned_koopman_eul.mat",
    "uav_train_data.mat",
}


def test_every_file_has_the_sha256_and_origin_of_the_manifest():
    m = manifest()
    assert m["repository"] == "https://github.com/Cafolkes/koopman-cbf" and m["modified"] is False
    assert {f["name"] for f in m["files"]} == EXPECTED == {p.name for p in SOURCE.glob("*.mat")}
    for f in m["files"]:
        raw = (SOURCE / f["name"]).read_bytes()
        assert hashlib.sha256(raw).hexdigest() == f["sha256"], f["name"]
        assert len(raw) == f["bytes"], f["name"]
        assert f["path"] == f"data/{f['name']}"
        assert f["commit"] == ("6d85d87" if f["name"] == "training_data_eul.mat" else "bac85cf")
    assert verify() == []


def test_the_mit_notice_travels_with_the_files():
    notice = (SOURCE / manifest()["notice"]).read_text()
    assert "MIT License" in notice and "Copyright (c) 2020 Carl Folkestad" in notice
    assert "The above copyright notice and this permission notice shall be included in all" in notice
    assert 'THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND' in notice
    readme = (SOURCE / "README.md").read_text()
    assert "Cafolkes/koopman-cbf" in readme and "bac85cf" in readme and "6d85d87" in readme
    assert "[LICENSE](LICENSE)" in readme
    docs = (REPO / "docs" / "reference_data.md").read_text()
    assert "kcbf/reference_data/koopman-cbf" in docs and "Copyright (c) 2020 Carl Folkestad" in docs


def test_verify_reports_a_changed_missing_or_unlisted_file(tmp_path, monkeypatch):
    copy = tmp_path / "koopman-cbf"
    shutil.copytree(SOURCE, copy)
    monkeypatch.setattr(refdata, "DATA_DIR", tmp_path)
    assert verify() == []
    raw = bytearray((copy / "dubin_train_data.mat").read_bytes())
    raw[-1] ^= 1
    (copy / "dubin_train_data.mat").write_bytes(bytes(raw))
    (copy / "uav_lambda_tuned.mat").unlink()
    (copy / "extra.mat").write_bytes(b"")
    (copy / "LICENSE").unlink()
    problems = "\n".join(verify())
    assert "dubin_train_data.mat: sha256" in problems and "uav_lambda_tuned.mat: missing" in problems
    assert "extra.mat: not listed" in problems and "license notice is missing" in problems


def test_every_shipped_file_is_package_data_of_the_wheel():
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    globs = patterns["kcbf.reference_data"]
    for path in SOURCE.iterdir():
        rel = path.relative_to(DATA_DIR).as_posix()
        assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} is not in the wheel's package-data"


@pytest.mark.parametrize(
    "data,name",
    [
        ("reference", "dubin_train_data.mat"),
        ("quadrotor_reference", "uav_train_data.mat"),
        ("quadrotor_reference_eul", "training_data_eul.mat"),
        ("quadrotor_reference_ge", "uav_ge_train_data.mat"),
    ],
)
def test_reference_configs_point_into_the_package_from_any_folder(data, name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = small_cfg(f"data={data}").data.path
    assert path == str(SOURCE / name) and (SOURCE / name).is_file()


def test_a_missing_or_outside_name_fails_naming_it():
    with pytest.raises(FileNotFoundError, match=r"'koopman-cbf/nope\.mat'.*dubin_train_data\.mat"):
        data_path("koopman-cbf/nope.mat")
    with pytest.raises(ValueError, match="outside"):
        data_path("../conf/config.yaml")
    with pytest.raises(ValueError, match="file name"):
        data_path("")
    cfg = OmegaConf.create({"data": {"path": "${kcbf_data:koopman-cbf/nope.mat}"}})
    with pytest.raises(InterpolationResolutionError, match=r"nope\.mat"):
        _ = cfg.data.path


def test_train_py_learns_from_the_reference_data_outside_the_checkout(tmp_path):
    run = tmp_path / "run"
    args = ["experiment=dubins_reference", "progress=false", "logger=none", f"hydra.run.dir={run}"]
    p = subprocess.run(
        [sys.executable, str(REPO / "train.py"), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((run / "train_metrics.json").read_text())
    assert m["train_trajectories"] == 160 and m["bound_coverage"] == 1.0
