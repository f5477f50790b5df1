"""Atomic file writes and strict JSON.

`atomic_write` writes into a temporary file beside the target, flushed and fsynced, then renames it over the
target: an interrupted write (exception, KeyboardInterrupt, power cut before the rename) leaves the previous
file intact. The temporary file is named ``.<target name>.<pid>.<n>.tmp``; an exception removes it, and a
SIGKILL (which runs no clean-up) leaves it behind until the next write of the same target, which removes the
temporary files of that target whose process is gone.

`write_json` / `write_jsonl` write JSON that strict readers (``JSON.parse``, ``jq``) accept: NaN and +-inf
become ``null`` (a missing value), numpy scalars and arrays become numbers and lists.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

_SEQ = itertools.count()
_IN_FLIGHT: set[Path] = set()  # this process's temporary files being written
_LOCK = threading.Lock()


def _temp_pattern(name: str) -> re.Pattern:
    return re.compile(rf"\.{re.escape(name)}\.(\d+)\.\d+\.tmp")


def is_temp_file(path: Path) -> bool:
    """Whether `path` is named like a temporary file of `atomic_write` (of any target)."""
    return re.fullmatch(r"\..+\.\d+\.\d+\.tmp", path.name) is not None


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (a killed child its parent has not reaped yet)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # no procfs: trust the signal check
        return True
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of target `path` left by processes that are gone (or by this process,
    from an earlier write that was cut short). Returns the removed paths."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    pattern, removed = _temp_pattern(path.name), []
    for tmp in path.parent.iterdir():
        m = pattern.fullmatch(tmp.name)
        if m is None:
            continue
        pid = int(m.group(1))
        with _LOCK:
            stale = tmp not in _IN_FLIGHT if pid == os.getpid() else not pid_alive(pid)
        if stale:
            try:
                tmp.unlink()
                removed.append(tmp)
            except FileNotFoundError:  # another writer cleaned it first
                pass
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call `write(fh)` on a temporary binary file beside `path` and rename it to `path`.

    Stale temporary files of the same target (their process is gone) are removed first.

    Args:
        path: the target file; its folder is created if needed.
        write: writes the whole content into the binary file handle it is given.

    Returns:
        The target path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{next(_SEQ)}.tmp"
    with _LOCK:
        _IN_FLIGHT.add(tmp)
    try:
        with open(tmp, "xb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        with _LOCK:
            _IN_FLIGHT.discard(tmp)
    return path


def strict_json(obj: Any) -> Any:
    """A copy of `obj` that `json.dumps(..., allow_nan=False)` accepts: non-finite floats become None,
    numpy scalars and arrays become Python numbers and lists, tuples become lists (recursively)."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        return strict_json(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_text(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text of `obj` (see `strict_json`)."""
    return json.dumps(strict_json(obj), indent=indent, allow_nan=False)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write `obj` as strict JSON (NaN and inf as null), atomically. Returns the path."""
    return write_text(path, json_text(obj) + "\n")


def write_jsonl(path: str | os.PathLike, rows: Iterable[Any]) -> Path:
    """Write one strict JSON object per line, atomically (all lines or none). Returns the path."""
    return write_text(path, "".join(json_text(r, indent=None) + "\n" for r in rows))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically. Returns the path."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda fh: fh.write(data))


def save_npz(path: str | os.PathLike, compressed: bool = False, **arrays) -> Path:
    """`np.savez` (or `np.savez_compressed`) of `arrays` into `path`, atomically. Returns the path."""
    save = np.savez_compressed if compressed else np.savez
    return atomic_write(path, lambda fh: save(fh, **arrays))


def save_figure(fig, path: str | os.PathLike, **kwargs) -> Path:
    """`fig.savefig` into `path` atomically, in the format of its suffix (e.g. png). Returns the path."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, **kwargs))
