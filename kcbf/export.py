"""The controller checkpoint: everything the online filter needs, self-describing and verifiable.

File layout (`torch.save`, loaded with ``weights_only=True``, no pickled objects):
    {"format": "kcbf-controller", "format_version": 1, "sha256": <hex of payload>, "payload": uint8 tensor}
The payload is itself a `torch.save`d dict: config, system (name, version, config), backup, dictionary (spec
and state_dict), A, C_x, C_x A^k, K, Ts, bound constants and the data-coverage index (the anchors); optionally
calibrated conformal margins ("margin", a statistical alternative to the bound, named as such).
Writes are atomic (temporary file + rename), so an interrupted save never destroys the previous file.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import re
from pathlib import Path

import numpy as np
import torch

from kcbf import __version__
from kcbf._io import atomic_write
from kcbf._validate import as_state_batch
from kcbf.backup import make_backup
from kcbf.bounds.conformal import ConformalMargin
from kcbf.bounds.error_bound import ErrorBound
from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.eigenfunction import EigenfunctionDictionary
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.dictionaries.neural import NeuralDictionary
from kcbf.dictionaries.polytrig import PolyTrigDictionary
from kcbf.dictionaries.quadrotor import QuadrotorDictionary
from kcbf.koopman.frame import YawFrameModel
from kcbf.koopman.model import KoopmanModel
from kcbf.systems import make_system
from kcbf.systems.symmetry import make_symmetry

FORMAT = "kcbf-controller"
FORMAT_VERSION = 1
DICTIONARY_TYPES = {"polytrig": PolyTrigDictionary.from_spec}


class CheckpointError(ValueError):
    """A controller checkpoint is missing, truncated, corrupted, or does not match what was asked for."""


def register_dictionary_type(name: str, factory) -> None:
    """Make `load_controller` able to rebuild dictionaries whose spec has ``type == name``."""
    DICTIONARY_TYPES[name] = factory


register_dictionary_type("neural", NeuralDictionary.from_spec)
register_dictionary_type("eigenfunction", EigenfunctionDictionary.from_spec)
register_dictionary_type(QuadrotorDictionary.TYPE, QuadrotorDictionary.from_spec)


def _gated_from_spec(spec: dict) -> GatedDictionary:
    base = spec["base"]
    if base.get("type") not in DICTIONARY_TYPES:
        raise CheckpointError(f"checkpoint: gated dictionary with unknown base type {base.get('type')!r}")
    return GatedDictionary(DICTIONARY_TYPES[base["type"]](base), int(spec["coord"]), list(spec["edges"]),
                           float(spec["width"]))


register_dictionary_type(GatedDictionary.TYPE, _gated_from_spec)


class Controller:
    """A deployed Koopman backup model with its certified error bound.

    predict(x)      x: (B, n) float64 -> xs (B, K+1, n), Q (B, K+1, n, n); index 0 is the present.
    error_bound(x)  -> (B, K+1) bound on ||x_k - xs[:, k]|| over the components `bound_components`.

    Periodic coordinates (`system.periodic_coords`, e.g. the Dubins heading): the flow commutes with a shift
    by the period, Phi_k(x + P e_j) = Phi_k(x) + P e_j, but a lift with the coordinate itself as a feature
    does not. A coordinate more than half a period beyond the range of the data (the bound's anchors; a
    robot whose heading winds up on a long patrol) is shifted by a multiple of P towards the data's middle
    before the lift, and the prediction shifted back (Q is unchanged). Inside that range nothing changes.
    """

    def __init__(self, system, backup, model: KoopmanModel, bound: ErrorBound, Ts: float, ts: float,
                 cfg: dict | None = None, meta: dict | None = None, margin: ConformalMargin | None = None):
        self.system, self.backup, self.model, self.bound = system, backup, model, bound
        self.margin = margin  # optional calibrated (statistical, not certified) margins
        self.Ts, self.ts = float(Ts), float(ts)
        self.cfg = cfg or {}
        self.meta = meta or {}
        self._periodic = self._periodic_plan()

    @property
    def n(self) -> int:
        return self.system.n

    @property
    def K(self) -> int:
        return self.model.K

    @property
    def bound_components(self) -> tuple[int, ...]:
        return self.bound.components

    def _periodic_plan(self) -> list[tuple[int, float, float, float, float]]:
        """(coordinate, period P, lowest and highest value left alone, middle of the data) for each periodic
        coordinate; left alone: within P / 2 of the range of the bound's anchors."""
        anchors = getattr(self.bound, "anchors", None)
        plan = []
        for j, P in sorted(getattr(self.system, "periodic_coords", {}).items()):
            j, P = int(j), float(P)
            lo, hi = ((float(anchors[:, j].min()), float(anchors[:, j].max())) if anchors is not None
                      else (0, 0))
            plan.append((j, P, lo - P / 2, hi + P / 2, (lo + hi) / 2))
        return plan

    def _shifts(self, x: np.ndarray) -> np.ndarray | None:
        """x (B, n) -> the multiples of their periods (B, n) to take off the periodic coordinates that lie
        beyond half a period of the data, or None when every coordinate is left alone (the common case)."""
        shift = None
        for j, P, a, b, mid in self._periodic:
            col = x[:, j]
            out = (col < a) | (col > b)
            if out.any():
                shift = np.zeros(x.shape) if shift is None else shift
                shift[out, j] = P * np.round((col[out] - mid) / P)
        return shift

    def _predict_torch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shift = self._shifts(x.detach().cpu().numpy()) if self._periodic else None
        if shift is None:
            return self.model.predict(x)
        s = torch.from_numpy(shift).to(x)
        xs, Q = self.model.predict(x - s)
        return xs + s[:, None, :], Q

    def predict(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        x = as_state_batch(x, self.n)
        with torch.no_grad():
            return self._predict_torch(x)

    def error_bound(self, x) -> torch.Tensor:
        return self.predict_with_bound(x)[2]

    def predict_with_bound(self, x):
        """One lift for everything the filter needs: xs, Q, bound e (B, K+1) and the bound's info dict."""
        x = as_state_batch(x, self.n)
        with torch.no_grad():
            xs, Q = self._predict_torch(x)
            e, info = self.bound.evaluate(x, xs)
        return xs, Q, e, info

    def margins_np(self, x: np.ndarray) -> np.ndarray:
        """The calibrated margins (B, K+1, G) at x (B, n), read at the model's canonical state when it
        predicts in a moving frame (as they were calibrated)."""
        if self.margin is None:
            raise ValueError("this controller has no calibrated margins")
        at = getattr(self.model, "canonical_np", None)
        return self.margin.evaluate_np(x if at is None else at(x))

    def step_quantities(self, x: np.ndarray):
        """numpy fast path for one control step: x (B, n) float64 (already validated) ->
        xs (B, K+1, n), Q (B, K+1, n, n), e (B, K+1), info dict of numpy arrays."""
        shift = self._shifts(x) if self._periodic else None
        if shift is None:
            xs, Q = self.model.predict_np(x)
        else:
            xs, Q = self.model.predict_np(x - shift)
            xs = xs + shift[:, None, :]
        in_region = self.backup.certified_region_np(x)
        e, info = self.bound.evaluate_np(x, xs, in_region)
        return xs, Q, e, info

    # ---- persistence -----------------------------------------------------------------------------------
    def state(self) -> dict:
        d = self.model.dictionary
        return {
            "kcbf_version": __version__,
            "system": {"name": self.system.name, "version": self.system.version,
                       "config": self.system.config()},
            "backup": {"name": self.backup.name, "config": self.backup.config()},
            "dictionary": {"spec": d.spec(), "state_dict": d.state_dict()},
            "koopman": {"A": self.model.A, "C": self.model.C, "CA": self.model.CA, "K": self.model.K,
                        "spectral_radius": self.model.spectral_radius(),
                        "norm_A": float(torch.linalg.matrix_norm(self.model.A, ord=2)),
                        "spectral_radius_dynamic": self.model.spectral_summary()["spectral_radius_dynamic"],
                        "norm_CA": torch.linalg.matrix_norm(self.model.CA, ord=2),  # ||C_x A^k||, k = 0..K
                        "frame": getattr(self.model, "frame", "world")},  # "yaw": kcbf.koopman.frame
            "Ts": self.Ts, "ts": self.ts,
            "bound": self.bound.state(),
            "margin": None if self.margin is None else self.margin.state(),
            "cfg": self.cfg, "meta": self.meta,
        }

    def save(self, path: str | os.PathLike) -> Path:
        return save_checkpoint(self.state(), path)


def save_checkpoint(payload: dict, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(payload, buf)
    raw = buf.getvalue()
    outer = {"format": FORMAT, "format_version": FORMAT_VERSION, "sha256": hashlib.sha256(raw).hexdigest(),
             "payload": torch.frombuffer(bytearray(raw), dtype=torch.uint8)}
    return atomic_write(path, lambda fh: torch.save(outer, fh))


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load and verify a checkpoint's payload dict (raises `CheckpointError` with the reason).

    Both layers are unpickled with ``weights_only=True``: a file that holds pickled code or objects is refused
    as unsafe, never run. This checks the file's integrity (layout, version, checksum), not what the payload
    means.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint: no such file {str(path)!r}")
    outer = _safe_load(path, path, "file")
    if not isinstance(outer, dict) or "format" not in outer:
        raise CheckpointError(f"checkpoint {path}: not a kcbf controller checkpoint (no 'format' key)")
    if outer["format"] != FORMAT:
        raise CheckpointError(
            f"checkpoint {path}: not a kcbf controller checkpoint (format {outer['format']!r})")
    for key in ("format_version", "sha256", "payload"):
        if key not in outer:
            raise CheckpointError(f"checkpoint {path}: missing key {key!r} (a {FORMAT} file has format, "
                                  "format_version, sha256 and payload)")
    ver = outer["format_version"]
    if ver != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {ver} is not supported by kcbf {__version__} "
            f"(reads version {FORMAT_VERSION}); re-export it with a matching kcbf")
    packed = outer["payload"]
    if not (isinstance(packed, torch.Tensor) and packed.dtype == torch.uint8 and packed.dim() == 1):
        raise CheckpointError(f"checkpoint {path}: payload: must be a 1-D uint8 tensor, got "
                              f"{_describe(packed)}")
    if not isinstance(outer["sha256"], str):
        raise CheckpointError(
            f"checkpoint {path}: sha256: must be a hex string, got {_describe(outer['sha256'])}")
    raw = packed.numpy().tobytes()
    if hashlib.sha256(raw).hexdigest() != outer["sha256"]:
        raise CheckpointError(f"checkpoint {path}: checksum mismatch, the file is corrupted")
    payload = _safe_load(io.BytesIO(raw), path, "payload")
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path}: payload: must be a dict, got {type(payload).__name__}")
    return payload


# torch names the first global it refused: "Unsupported global: GLOBAL mod.Name was not an allowed global"
# or "Trying to load unsupported GLOBAL posix.system whose module posix is blocked"
_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+)")


def _safe_load(src: Path | io.BytesIO, path: Path, what: str):
    """``torch.load(src, weights_only=True)``, its failures as `CheckpointError`.

    A pickle that needs a global torch does not allowlist (a class, or a function such as ``os.system`` that
    a ``__reduce__`` would call) is reported as refused and unsafe, apart from a damaged file.

    Args:
        src: the file, or the payload's bytes.
        path: the checkpoint file, for the messages.
        what: "file" (the outer layer) or "payload".
    """
    try:
        return torch.load(src, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        hit = _REFUSED_GLOBAL.search(str(exc))
        if hit is None:
            raise _damaged(path, what, exc) from exc
        where = "" if what == "file" else f"{what} "
        raise CheckpointError(
            f"checkpoint {path}: {where}refused as unsafe (it contains pickled code/objects: "
            f"{hit.group(1).rstrip('.,')}), not loaded") from exc
    except Exception as exc:
        raise _damaged(path, what, exc) from exc


def _damaged(path: Path, what: str, exc: Exception) -> CheckpointError:
    if what == "file":
        return CheckpointError(
            f"checkpoint {path}: truncated or corrupted file ({type(exc).__name__}: {exc})")
    return CheckpointError(f"checkpoint {path}: {what} unreadable ({exc})")


def _describe(v) -> str:
    if isinstance(v, torch.Tensor):
        return f"a {v.dtype} tensor of shape {tuple(v.shape)}"
    return type(v).__name__


def _build_dictionary(entry: dict) -> Dictionary:
    spec = entry["spec"]
    kind = spec.get("type")
    if kind not in DICTIONARY_TYPES:
        raise CheckpointError(
            f"checkpoint: unknown dictionary type {kind!r}; known: {sorted(DICTIONARY_TYPES)}")
    d = DICTIONARY_TYPES[kind](spec)
    d.load_state_dict(entry["state_dict"])
    return d.to(torch.float64)


def load_controller(path: str | os.PathLike, system: str | None = None) -> Controller:
    """Rebuild a `Controller` from a checkpoint.

    Args:
        system: if given, the system name the checkpoint must be for.
    """
    p = read_checkpoint(path)
    try:
        sysinfo = p["system"]
        if system is not None and sysinfo["name"] != system:
            raise CheckpointError(
                f"checkpoint {path}: trained for system {sysinfo['name']!r}, not {system!r}")
        sys_obj = make_system(sysinfo["name"], **sysinfo["config"])
        if sys_obj.version != sysinfo["version"]:
            raise CheckpointError(
                f"checkpoint {path}: made for {sysinfo['name']} dynamics version {sysinfo['version']}, "
                f"this kcbf has version {sys_obj.version}")
        backup = make_backup(p["backup"]["name"], sys_obj, **p["backup"]["config"])
        dictionary = _build_dictionary(p["dictionary"])
        kp = p["koopman"]
        model = KoopmanModel(dictionary, kp["A"], int(kp["K"]))
        frame = kp.get("frame", "world")
        if frame == "yaw":
            model = YawFrameModel(model)
        elif frame != "world":
            raise CheckpointError(f"checkpoint {path}: unknown prediction frame {frame!r} (world | yaw)")
        b = p["bound"]
        bound = ErrorBound(b["components"], make_symmetry(b["symmetry"]), b["anchors"], b["rel_future"],
                           b["gains"], b["jump"], b["gains_certified"], backup.certified_region,
                           n_candidates=b["n_candidates"], ood_distance=b["ood_distance"],
                           prop2=b.get("prop2"), first_order=b.get("first_order"), groups=b.get("groups"))
        margin = ConformalMargin.from_state(p["margin"]) if p.get("margin") is not None else None
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: incomplete or inconsistent content ({exc!r})") from exc
    return Controller(sys_obj, backup, model, bound, p["Ts"], p["ts"], p.get("cfg"), p.get("meta"),
                      margin=margin)
