"""Checkpoint files torch must not unpickle, and an incomplete outer layer: refused with a reason.

A file that holds pickled code or objects (torch's weights-only unpickler refuses a global it does not
allowlist) is reported as unsafe, not as truncated, and its code does not run; an outer dict without one of
its keys names the key.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
from pathlib import Path

import pytest
import torch
from _helpers import train_small

from kcbf import CheckpointError, load_controller
from kcbf.export import FORMAT, FORMAT_VERSION


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path, _ = train_small(tmp_path_factory.mktemp("train"))
    return path


def _refused(path: Path, field: str, detail: str = "") -> None:
    """load_controller(path) raises CheckpointError naming the file and the field (regex `field`)."""
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: {field}: {detail}"):
        load_controller(path)


def _outer(data: bytes, path: Path) -> Path:
    """A checkpoint file around raw payload bytes, with their valid checksum (`save_checkpoint`'s layout)."""
    outer = {"format": FORMAT, "format_version": FORMAT_VERSION, "sha256": hashlib.sha256(data).hexdigest(),
             "payload": torch.frombuffer(bytearray(data), dtype=torch.uint8)}
    torch.save(outer, path)
    return path


# ---- 6. the outer layer ----------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["payload", "sha256", "format", "format_version"])
def test_outer_dict_missing_key(ckpt, tmp_path, key):
    outer = torch.load(ckpt, map_location="cpu", weights_only=True)
    del outer[key]
    path = tmp_path / "controller.pt"
    torch.save(outer, path)
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: .*'{key}'"):
        load_controller(path)


def test_payload_not_a_dict(tmp_path):
    raw = io.BytesIO()
    torch.save([1, 2, 3], raw)
    data = raw.getvalue()
    path = _outer(data, tmp_path / "controller.pt")
    _refused(path, "payload", "must be a dict, got list")


# ---- 7. pickled code -------------------------------------------------------------------------------------
class SomeClass:
    """Any class: torch's weights-only unpickler does not allowlist it."""


class _OpensMarker:
    """Unpickled without weights_only, this creates the marker file (``open(marker, "w")``)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


class _CallsSystem:
    """The classic payload: unpickled without weights_only, this runs a shell command."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize(("make", "name"), [
    (lambda marker: SomeClass(), r"\S*SomeClass"),
    (_OpensMarker, r"\S*open"),
    (_CallsSystem, r"\S*system"),
], ids=["class", "reduce-open", "reduce-os-system"])
def test_malicious_file_refused_as_unsafe(tmp_path, make, name):
    marker = tmp_path / "marker"
    path = tmp_path / "controller.pt"
    torch.save({"format": FORMAT, "x": make(marker)}, path)
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: refused as unsafe "
                                              rf"\(it contains pickled code/objects: {name}\), not loaded$"):
        load_controller(path)
    assert not marker.exists()


def test_malicious_payload_with_valid_checksum_refused_and_not_run(tmp_path):
    marker = tmp_path / "marker"
    raw = io.BytesIO()
    torch.save({"x": _OpensMarker(marker)}, raw)
    data = raw.getvalue()
    # the control: unpickled without weights_only, this payload does run (and creates the marker)
    torch.load(io.BytesIO(data), weights_only=False)["x"].close()
    assert marker.exists()
    marker.unlink()
    path = _outer(data, tmp_path / "controller.pt")
    unsafe = r"payload refused as unsafe \(it contains pickled code/objects: \S*open\), not loaded$"
    with pytest.raises(CheckpointError, match=rf"^checkpoint {re.escape(str(path))}: {unsafe}"):
        load_controller(path)
    assert not marker.exists()


def test_truncated_file_still_reported_as_damaged(ckpt, tmp_path):
    path = tmp_path / "controller.pt"
    path.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated or corrupted file") as info:
        load_controller(path)
    assert "unsafe" not in str(info.value)
