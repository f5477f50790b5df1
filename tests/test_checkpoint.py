"""Controller checkpoint: round trip, verification, atomic writes."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from kcbf import CheckpointError, load_controller
from kcbf.export import FORMAT_VERSION, read_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def ckpt(small_dubins_checkpoint):
    return small_dubins_checkpoint


def _states(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.5, -1.0, 0.0, 0.0], dtype=torch.float64)
    hi = torch.tensor([1.5, 1.0, 0.15, 6.28], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(n, 4, generator=g, dtype=torch.float64)


def test_round_trip_identical_outputs(ckpt, tmp_path):
    a = load_controller(ckpt)
    a.save(tmp_path / "copy.pt")
    b = load_controller(tmp_path / "copy.pt")
    x = _states()
    xa, Qa = a.predict(x)
    xb, Qb = b.predict(x)
    assert torch.equal(xa, xb) and torch.equal(Qa, Qb)
    assert torch.equal(a.error_bound(x), b.error_bound(x))
    assert torch.equal(a.model.A, b.model.A)


def test_checkpoint_is_self_describing(ckpt):
    p = read_checkpoint(ckpt)
    for key in ("system", "backup", "dictionary", "koopman", "bound", "cfg", "Ts", "ts", "kcbf_version"):
        assert key in p
    assert p["system"]["name"] == "dubins"
    K = p["koopman"]["K"]
    assert p["koopman"]["CA"].shape == (K + 1, 4, p["dictionary"]["state_dict"]["E"].shape[0])
    assert p["bound"]["anchors"].shape[1] == 4  # the data-coverage index
    C = p["koopman"]["C"]
    assert torch.equal(p["koopman"]["CA"][0], C)


def test_public_contract_shapes(ckpt):
    ctrl = load_controller(ckpt)
    x = _states(5)
    xs, Q = ctrl.predict(x)
    e = ctrl.error_bound(x)
    assert xs.shape == (5, ctrl.K + 1, 4) and Q.shape == (5, ctrl.K + 1, 4, 4) and e.shape == (5, ctrl.K + 1)
    assert torch.allclose(xs[:, 0], x, atol=1e-12, rtol=0)  # index 0 is now
    assert torch.allclose(Q[:, 0], torch.eye(4, dtype=torch.float64).expand(5, 4, 4), atol=1e-12, rtol=0)
    assert ctrl.bound_components == (0, 1)


def test_missing_file():
    with pytest.raises(CheckpointError, match="no such file"):
        load_controller("/nonexistent/controller.pt")


def test_truncated_file(ckpt, tmp_path):
    raw = ckpt.read_bytes()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_controller(bad)


def test_flipped_bytes_detected(ckpt, tmp_path):
    raw = bytearray(ckpt.read_bytes())
    # flip bytes in the middle of the payload (not the zip directory): the checksum must catch it
    for i in range(len(raw) // 2, len(raw) // 2 + 16):
        raw[i] ^= 0xFF
    bad = tmp_path / "flip.pt"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="checksum|corrupted"):
        load_controller(bad)


def test_wrong_version_and_system(ckpt, tmp_path):
    outer = torch.load(ckpt, weights_only=True)
    outer["format_version"] = FORMAT_VERSION + 1
    torch.save(outer, tmp_path / "v.pt")
    with pytest.raises(CheckpointError, match="format version"):
        load_controller(tmp_path / "v.pt")
    with pytest.raises(CheckpointError, match="trained for system 'dubins'"):
        load_controller(ckpt, system="quadrotor")
    payload = read_checkpoint(ckpt)
    payload["system"]["version"] = "0"
    save_checkpoint(payload, tmp_path / "sv.pt")
    with pytest.raises(CheckpointError, match="dynamics version"):
        load_controller(tmp_path / "sv.pt")
    payload["system"]["version"] = "1"
    del payload["bound"]
    save_checkpoint(payload, tmp_path / "nb.pt")
    with pytest.raises(CheckpointError, match="incomplete"):
        load_controller(tmp_path / "nb.pt")


def test_not_a_checkpoint(tmp_path):
    torch.save({"hello": 1}, tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="not a kcbf controller checkpoint"):
        load_controller(tmp_path / "x.pt")


def test_interrupted_save_keeps_previous(ckpt, tmp_path, monkeypatch):
    target = tmp_path / "controller.pt"
    shutil.copy(ckpt, target)
    before = target.read_bytes()
    ctrl = load_controller(target)
    real_save = torch.save
    calls = {"n": 0}

    def dying_save(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # the outer write to the temporary file
            f.write(b"partial")
            raise KeyboardInterrupt("power cut")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        ctrl.save(target)
    monkeypatch.setattr(torch, "save", real_save)
    assert target.read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))
    load_controller(target)  # still valid
    np.testing.assert_equal(len(before) > 0, True)
