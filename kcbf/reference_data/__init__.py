"""Data shipped inside the package: the paper authors' `.mat` files in ``kcbf/reference_data/koopman-cbf/``
(unmodified, with their MIT notice ``LICENSE`` and a ``manifest.json`` of their origin and sha256).

Configs name them with the ``kcbf_data`` resolver, which gives the absolute path of the file inside the
installed package, whatever the working directory::

    data:
      path: ${kcbf_data:koopman-cbf/dubin_train_data.mat}

The resolver is registered when `kcbf` is imported (every entry point imports it before Hydra composes the
config); `register_resolver` registers it again, e.g. after `OmegaConf.clear_resolvers()`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent
RESOLVER = "kcbf_data"


def data_path(name: str) -> Path:
    """The absolute path of the shipped file `name` ("<source>/<file>", e.g.
    ``"koopman-cbf/dubin_train_data.mat"``).

    Raises:
        FileNotFoundError: naming the file and the folder, and listing the files shipped there.
        ValueError: `name` is empty or points outside ``kcbf/reference_data``.
    """
    if not isinstance(name, str) or not name.strip():
        example = "koopman-cbf/dubin_train_data.mat"
        raise ValueError(f"{RESOLVER}: expected a file name such as {example!r}, got {name!r}")
    path = (DATA_DIR / name).resolve()
    if not path.is_relative_to(DATA_DIR):
        raise ValueError(f"{RESOLVER}: {name!r} points outside {DATA_DIR}")
    if not path.is_file():
        folder = path.parent
        shipped = sorted(p.name for p in folder.glob("*.mat")) if folder.is_dir() else []
        raise FileNotFoundError(
            f"{RESOLVER}: {name!r} is not in this installation of kcbf ({path} does not exist); "
            + (f"{folder} holds {', '.join(shipped)}" if shipped else f"there is no folder {folder}")
        )
    return path


def manifest(source: str = "koopman-cbf") -> dict:
    """The ``manifest.json`` of a shipped source: repository, license, notice file and, per file, the commit
    and path it was taken from, its size and sha256."""
    return json.loads((DATA_DIR / source / "manifest.json").read_text(encoding="utf-8"))


def verify(source: str = "koopman-cbf") -> list[str]:
    """What is wrong with a shipped source, as sentences (empty: every file of the manifest is present with
    its size and sha256, no unlisted data file lies beside them, and the notice file is there)."""
    folder = DATA_DIR / source
    m = manifest(source)
    problems = []
    listed = {f["name"] for f in m["files"]}
    for f in m["files"]:
        path = folder / f["name"]
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        raw = path.read_bytes()
        if len(raw) != f["bytes"]:
            problems.append(f"{path}: {len(raw)} bytes, manifest says {f['bytes']}")
        digest = hashlib.sha256(raw).hexdigest()
        if digest != f["sha256"]:
            problems.append(f"{path}: sha256 {digest}, manifest says {f['sha256']}")
    for path in sorted(folder.glob("*.mat")):
        if path.name not in listed:
            problems.append(f"{path}: not listed in {folder / 'manifest.json'}")
    if not (folder / m["notice"]).is_file():
        problems.append(f"{folder / m['notice']}: the license notice is missing")
    return problems


def register_resolver() -> None:
    """Register ``${kcbf_data:NAME}`` (`data_path` as a string) with OmegaConf (replacing an earlier one)."""
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver(RESOLVER, lambda name: str(data_path(name)), replace=True)
