"""The controller checkpoint: everything the online filter needs, self-describing and verifiable.

File layout (`torch.save`, loaded with ``weights_only=True``, no pickled objects):
    {"format": "kcbf-controller", "format_version": 2, "sha256": <hex of payload>, "payload": uint8 tensor}
The payload is itself a `torch.save`d dict:
    components  what was trained: {"system": S, "backup": B, "dictionary": {"class", "spec"}}
    system      S = {"class", "name", "version", "config"}, rebuilt as ``cls(**config)``
    backup      B = {"class", "name", "version", "config"}, rebuilt as ``cls(system, **config)``
    dictionary  {"class", "spec", "state_dict"}, rebuilt as ``cls.from_spec(spec)``, then ``load_state_dict``
    koopman     A, C_x, C_x A^k (k = 0..K), K, the prediction frame, spectral summaries
    Ts, ts, bound (its constants and the data-coverage index: the anchors), margin (optional calibrated
    conformal margins, a statistical alternative to the bound, named as such), cfg (the composed config the
    controller was trained with), meta, kcbf_version.
A class is recorded as its import path "package.module.QualName" (`kcbf._imports.class_path`, the form of
Hydra's ``_target_``); the system and backup records are the ones under "components" (stored once).
Version-1 files named their classes by registry name: they are read through `_V1_CLASSES`.

`load_controller` checks the checksum (`read_checkpoint`), then what the payload means (`check_payload`),
before it builds anything.
Writes are atomic (temporary file + rename), so an interrupted save never destroys the previous file.

Import safety: both layers are unpickled with ``weights_only=True`` (tensors and plain containers only): a
file that holds pickled objects or code is refused, never run. Classes are stored as strings, and a load
imports only kcbf's own modules unless the caller passes ``allow_imports=True``; then the modules the
checkpoint names outside kcbf are imported (their code runs, and their classes' constructors and
``from_spec``). Without it a system or backup from outside kcbf can be passed as an object instead, checked
against the record; nothing else from the file is ever executed.
"""

from __future__ import annotations

import hashlib
import io
import math
import numbers
import os
import pickle
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np
import torch

from kcbf import __version__, _jit
from kcbf._imports import class_path, import_class, is_class_path
from kcbf._io import atomic_write
from kcbf._validate import as_state_array, as_state_batch
from kcbf.backup.base import BackupPolicy
from kcbf.bounds.conformal import ConformalMargin
from kcbf.bounds.error_bound import ErrorBound, as_tensors
from kcbf.bounds.kinds import BOUND_KINDS, legacy_kind
from kcbf.bounds.pac import scenario_sample_size
from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.koopman import kernels
from kcbf.koopman.frame import frame_model, model_from_frame_spec
from kcbf.koopman.model import KoopmanModel
from kcbf.systems.base import ControlAffineSystem
from kcbf.systems.symmetry import make_symmetry

FORMAT = "kcbf-controller"
FORMAT_VERSION = 2
READS = (1, FORMAT_VERSION)  # format versions read_checkpoint accepts (1: registry names, upgraded on read)
PERIODIC_RANGE = 1e5  # periods: the certified range |x_j| <= PERIODIC_RANGE P of a periodic coordinate
# `Controller.predict` and friends: CPU batches up to this size take the numpy path (the filters'). Up to
# ~32 Dubins states its matrix products stay below the size at which numpy's BLAS starts threads (~2.6e5
# multiply-adds), so small calls use one thread whatever the machine's load; beyond, it still measured 5-20x
# faster per state than the torch path (B = 100 and 1,000 on the 2-core CPU of docs/benchmarks.md).
FAST_PATH_MAX_BATCH = 1024
_F64 = np.dtype(np.float64)
_GATED = class_path(GatedDictionary)  # the one shipped dictionary that nests another (its "base")
# format version 1: the registry names of systems, backups and dictionary types, and their classes
_V1_CLASSES = {
    "system": {"dubins": "kcbf.systems.dubins.DubinsCar", "linear": "kcbf.systems.linear.LinearSystem",
               "slow_manifold": "kcbf.systems.linear.SlowManifold",
               "quadrotor": "kcbf.systems.quadrotor.Quadrotor"},
    "backup": {"brake_and_turn": "kcbf.backup.dubins.BrakeAndTurn",
               "linear_feedback": "kcbf.backup.linear.LinearFeedback",
               "hover_pd": "kcbf.backup.quadrotor.HoverPD"},
    "dictionary": {"polytrig": "kcbf.dictionaries.polytrig.PolyTrigDictionary",
                   "neural": "kcbf.dictionaries.neural.NeuralDictionary",
                   "eigenfunction": "kcbf.dictionaries.eigenfunction.EigenfunctionDictionary",
                   "quadrotor": "kcbf.dictionaries.quadrotor.QuadrotorDictionary", "gated": _GATED},
}


class CheckpointError(ValueError):
    """A controller checkpoint is missing, truncated, corrupted, or does not match what was asked for."""


class Controller:
    """A deployed Koopman backup model with its certified error bound.

    predict(x)      x: (B, n) float64 -> xs (B, K+1, n), Q (B, K+1, n, n); index 0 is the present.
    error_bound(x)  -> (B, K+1) bound on ||x_k - xs[:, k]|| over the components `bound_components`.

    Both take tensors or numpy arrays and return tensors. CPU batches up to FAST_PATH_MAX_BATCH (1,024)
    states are computed by the numpy path the filters use (`step_quantities`), larger ones and tensors on
    another device by torch: the same values to rounding, and a one-state call that neither waits for nor
    depends on torch's intra-op threads.

    Periodic coordinates (`system.periodic_coords`, e.g. the Dubins heading): the flow commutes with a shift
    by the period, Phi_k(x + P e_j) = Phi_k(x) + P e_j, but a lift with the coordinate itself as a feature
    does not. A coordinate more than half a period beyond the range of the data (the bound's anchors; a
    robot whose heading winds up on a long patrol) is shifted by a multiple of P towards the data's middle
    before the lift, and the prediction shifted back (Q is unchanged). Inside that range nothing changes.

    Certified range of a periodic coordinate: |x_j| <= PERIODIC_RANGE periods (6.3e5 rad for a heading).
    Beyond it float64 cannot carry the state's own evolution (at |theta| = 1e13 rad one unit in the last
    place is 2e-3 rad, the size of a heading increment's rounding): the bound is +inf there, as outside
    the backup's certified region (`certified_region_np`), and a filter applies the backup.

    Args:
        system (ControlAffineSystem): the task's system.
        backup (BackupPolicy): its backup policy.
        model: the Koopman model of the backup's closed loop.
        bound: its certified error bound.
        Ts: the sampling period of the model (s).
        ts: the zero-order-hold inner step (s).
        cfg: the composed config it was trained with (plain values), stored as it is.
        meta: anything else worth recording (data provenance, fit summaries).
        margin: optional calibrated conformal margins (statistical, not certified).
        components: how the system and the backup were built, where the caller knows better than the objects
            (the pipeline: the ``_target_`` and keyword arguments it instantiated them with):
            ``{"system": {"class": "pkg.mod.MyRobot", "config": {...}}, "backup": {...}}``, every key
            optional. "class" must name the object's own class (any import path of it; the class's own path
            is stored); "config" replaces ``obj.config()`` as the constructor keyword arguments a checkpoint
            rebuilds it with. Names and versions always come from the objects.

    Attributes:
        components: what a checkpoint records of the parts: {"system": {"class", "name", "version",
            "config"}, "backup": {same}, "dictionary": {"class", "spec"}}, fixed at construction.

    Raises:
        ValueError: a component override that is not one, or a name, version or config a checkpoint cannot
            store (configs hold plain Python values only: dict, list, tuple, str, int, float, bool, None).
    """

    def __init__(self, system, backup, model: KoopmanModel, bound: ErrorBound, Ts: float, ts: float,
                 cfg: dict | None = None, meta: dict | None = None, margin: ConformalMargin | None = None,
                 components: dict | None = None):
        self.system, self.backup, self.model, self.bound = system, backup, model, bound
        self.margin = margin  # optional calibrated (statistical, not certified) margins
        self.Ts, self.ts = float(Ts), float(ts)
        self.cfg = cfg or {}
        self.meta = meta or {}
        self.components = _components(system, backup, model.dictionary, components or {})
        self._periodic = self._periodic_plan()
        self._left_alone = [(j, a, b) for j, _, a, b, _ in self._periodic]  # `_express`
        self._one_shape = (1, int(system.n))
        self._identity = np.eye(int(system.n))  # `error_bound`'s directions for `step_one`

    @property
    def n(self) -> int:
        """State dimension."""
        return self.system.n

    @property
    def K(self) -> int:
        """Backup horizon: predictions have K + 1 samples, the present first."""
        return self.model.K

    @property
    def bound_components(self) -> tuple[int, ...]:
        """The state coordinates the error bound bounds (e.g. the position)."""
        return self.bound.components

    def certified_region_np(self, x: np.ndarray) -> np.ndarray:
        """States where the bound holds: the backup's certified region, with every periodic coordinate
        within PERIODIC_RANGE periods (class docstring). x (B, n) -> (B,) bool."""
        ok = np.asarray(self.backup.certified_region_np(x), dtype=bool)
        if x.shape[0] == 1:  # one state (the filter's step): the periodic test in Python floats
            for j, P, *_ in self._periodic:
                if not abs(float(x[0, j])) <= PERIODIC_RANGE * P:
                    return np.zeros(1, dtype=bool)
            return ok
        for j, P, *_ in self._periodic:
            ok = ok & (np.abs(x[:, j]) <= PERIODIC_RANGE * P)
        return ok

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
        if x.shape[0] <= 16:  # a few states: Python floats (a NaN is never in range, and never shifted below)
            if all(a <= v <= b for j, _, a, b, _ in self._periodic for v in x[:, j].tolist()):
                return None
        shift = None
        for j, P, a, b, mid in self._periodic:
            col = x[:, j]
            if a <= col.min() and col.max() <= b:  # the common case in two reductions (False for a NaN)
                continue
            out = (col < a) | (col > b)
            if out.any():
                shift = np.zeros(x.shape) if shift is None else shift
                shift[out, j] = P * np.round((col[out] - mid) / P)
        return shift

    def _predict_torch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shift = self._shifts(x.detach().cpu().resolve_neg().numpy()) if self._periodic else None
        if shift is None:
            return self.model.predict(x)
        s = torch.from_numpy(shift).to(x)
        xs, Q = self.model.predict(x - s)
        return xs + s[:, None, :], Q

    def _numpy_states(self, x) -> np.ndarray | None:
        """x as a checked (B, n) float64 numpy array (a view of a CPU tensor) when the numpy path serves it:
        a CPU float64 batch of at most FAST_PATH_MAX_BATCH states, a model with a numpy path whose arrays
        are on the CPU. Else None: the torch path (and its checks and messages) answers."""
        if isinstance(x, torch.Tensor):  # few torch calls: each costs microseconds when the caches are cold
            if x.dtype is not torch.float64:
                return None
            try:
                x = x.numpy()  # a view; refused on another device, with grad, sparse or with a negative bit
            except (RuntimeError, TypeError):
                if not x.is_cpu or x.layout is not torch.strided:
                    return None
                x = x.detach().resolve_neg().numpy()
        elif not isinstance(x, np.ndarray):
            return None
        if x.ndim != 2 or not 0 < x.shape[0] <= FAST_PATH_MAX_BATCH or not self._numpy_model():
            return None
        return as_state_array(x, self.n)  # the checks and messages of as_state_batch

    def _numpy_model(self) -> bool:
        """Whether the model predicts through numpy (`predict_np`) without torch: a dictionary with a numpy
        path (`stack_np` or `features_and_jacobian_np`), the model's arrays on the CPU. Cached for the
        model's C_x A^k tensor (a model moved to another device has another)."""
        CA = self.model.CA
        cached = self.__dict__.get("_numpy_model_for")
        if cached is None or cached[0] is not CA:
            d = self.model.dictionary
            numpy_lift = hasattr(d, "stack_np") or hasattr(d, "features_and_jacobian_np")
            cached = self.__dict__["_numpy_model_for"] = (CA, numpy_lift and CA.device.type == "cpu")
        return cached[1]

    def predict(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """The predicted backup trajectory and its sensitivity.

        CPU batches up to FAST_PATH_MAX_BATCH states go through the numpy path of the filters
        (`step_quantities`), which does not touch torch's intra-op thread pool: one state costs about what
        `model.predict_np` costs, and stays so when other processes load the CPU. Larger batches, tensors on
        another device and models without a numpy path take the torch path. The two agree to rounding.

        Args:
            x (torch.Tensor | numpy.ndarray): (B, n) float64 states, finite.

        Returns:
            xs (B, K+1, n) and Q (B, K+1, n, n) = d xs / dx, float64 tensors; index 0 is the present.

        Raises:
            ValueError: a state of the wrong shape or dtype, or not finite.
        """
        out = self._express(x)
        if out is not None:
            return out
        xn = self._numpy_states(x)
        if xn is not None:
            xs, Q = self._predict_np(xn)
            return torch.from_numpy(np.ascontiguousarray(xs)), torch.from_numpy(np.ascontiguousarray(Q))
        x = as_state_batch(x, self.n)
        with torch.no_grad():
            return self._predict_torch(x)

    def _express_state(self, x) -> tuple[tuple, np.ndarray] | None:
        """The state of the online API's one-state lanes (`_express`, `error_bound`): one (1, n) float64
        state, a CPU tensor without grad (read through its numpy view, no copy) or a numpy array, for a model
        the express lane serves -> (its plan, `_lean`; the state as a (1, n) numpy array, a view). None for
        anything else: then `_numpy_states` or the torch path answers, with their checks and messages. The
        values are not checked here (the callers do, or let the kernels' finite flag stand for it)."""
        lean = self._lean()
        if lean is None:
            return None
        if type(x) is torch.Tensor:
            try:
                xn = x.numpy()  # a view; refused for grad, another device, a sparse layout or a negative bit
            except (RuntimeError, TypeError):
                return None
        elif type(x) is np.ndarray:
            xn = x
        else:
            return None
        return (lean, xn) if xn.dtype is _F64 and xn.shape == self._one_shape else None

    def _lean(self) -> tuple | None:
        """What `_express` calls, looked up once per model: (the one-state lift (1, n) -> (D, 1 + n) or None,
        C_x A^k in the kernels' layout, K + 1, n, the periodic coordinates' ranges), or None where the
        express lane does not serve (no `KoopmanModel`, kernels off, no numpy path, a model off the CPU).
        Rebuilt when the model, its C_x A^k, its dictionary or the kernels' switch change."""
        m = self.model
        c = self.__dict__.get("_lean_for")
        if c is None or c[0] is not m or c[1] is not getattr(m, "CA", None) or c[2] is not getattr(
                m, "dictionary", None) or c[3] is not _jit.ENABLED:
            lean = None
            if type(m) is KoopmanModel and _jit.ENABLED and self._numpy_model():
                d = m.dictionary
                lift = getattr(d, "stack_one_np", None) or m._stack_one
                lean = (lift, m._CA_T, m.K + 1, m._n, tuple(self._left_alone))
            c = self.__dict__["_lean_for"] = (m, getattr(m, "CA", None), getattr(m, "dictionary", None),
                                              _jit.ENABLED, lean)
        return c[4]

    def _express(self, x) -> tuple[torch.Tensor, torch.Tensor] | None:
        """`predict` of one (1, n) float64 state (a CPU tensor without grad, read through its numpy view, or a
        numpy array) whose periodic coordinates need no shift, in as few Python steps as it takes: the
        dictionary's one-state lift and `kcbf.koopman.kernels.predict_one`, as `KoopmanModel.predict_one_np`
        -> xs, Q tensors. None for anything else and for a result that is not finite (a NaN or inf in the
        state, or an extreme state): the general path answers those, with its checks and messages."""
        one = self._express_state(x)
        if one is None:
            return None
        (lift, CAT, K1, n, periodic), xn = one
        for j, a, b in periodic:  # a periodic coordinate beyond the data: the general path shifts it
            if not a <= xn.item(0, j) <= b:  # (False for a NaN)
                return None
        S = lift(xn)
        if S is None:
            return None
        xs, Q = np.empty((1, K1, n)), np.empty((1, K1, n, n))
        if not kernels.predict_one(S, CAT, xs[0], Q[0]):
            return None
        return torch.from_numpy(xs), torch.from_numpy(Q)

    def error_bound(self, x) -> torch.Tensor:
        """The certified bound on the prediction error. One state: the single-robot filter's compiled step
        (`step_one`, the bound alone wrapped as a tensor); else the path of `predict_with_bound`.

        Args:
            x (torch.Tensor | numpy.ndarray): (B, n) float64 states.

        Returns:
            (B, K+1) bound on ||x_k - xs[:, k]|| over `bound_components` (+inf where nothing is certified).
        """
        lane = self._express_state(x)
        if lane is not None and math.isfinite(sum(lane[1][0].tolist())):  # one state: the filter's step
            step = self.step_one(np.ascontiguousarray(lane[1][0]), self._identity)
            if step is not None:
                return torch.from_numpy(step[2][None])
        return self.predict_with_bound(x)[2]

    def predict_with_bound(self, x) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """One lift for everything the filter needs; the path as in `predict`.

        Args:
            x (torch.Tensor | numpy.ndarray): (B, n) float64 states.

        Returns:
            xs (B, K+1, n), Q (B, K+1, n, n), the bound e (B, K+1) and the bound's info dict, all tensors.
        """
        xn = self._numpy_states(x)
        if xn is not None:
            xs, Q, e, info = self.step_quantities(xn)
            return (torch.from_numpy(np.ascontiguousarray(xs)), torch.from_numpy(np.ascontiguousarray(Q)),
                    torch.from_numpy(e), as_tensors(info))
        x = as_state_batch(x, self.n)
        with torch.no_grad():
            xs, Q = self._predict_torch(x)
        x_np = x.detach().cpu().resolve_neg().numpy()
        e, info = self.bound.evaluate_np(x_np, xs.numpy(), self.certified_region_np(x_np))
        return xs, Q, torch.from_numpy(e), as_tensors(info)

    def _predict_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`model.predict_np` with the periodic coordinates carried to the data (class docstring)."""
        shift = self._shifts(x) if self._periodic else None
        if shift is None:
            return self.model.predict_np(x)
        xs, Q = self.model.predict_np(x - shift)
        xs += shift[:, None, :]  # predict_np's arrays are new (or views of one): no second (B, K+1, n) array
        return xs, Q

    def margins_np(self, x: np.ndarray) -> np.ndarray:
        """The calibrated margins (B, K+1, G) at x (B, n), read at the model's canonical state when it
        predicts in a moving frame (as they were calibrated)."""
        if self.margin is None:
            raise ValueError("this controller has no calibrated margins")
        at = getattr(self.model, "canonical_np", None)
        return self.margin.evaluate_np(x if at is None else at(x))

    def step_quantities(self, x: np.ndarray, directions: np.ndarray | None = None):
        """numpy fast path for one control step: x (B, n) float64 (already validated) ->
        xs (B, K+1, n), Q (B, K+1, n, n), e (B, K+1), info dict of numpy arrays.

        With `directions` (B, n, c) (a filter's g(x)), the second output is Q @ directions (B, K+1, n, c)
        instead of Q, computed with the prediction in one GEMM (`KoopmanModel.predict_directions_np`)."""
        shift = self._shifts(x) if self._periodic else None
        xm = x if shift is None else x - shift
        if directions is None:
            xs, Q = self.model.predict_np(xm)
        else:
            xs, Q = self.model.predict_directions_np(xm, directions)
        if shift is not None:
            xs += shift[:, None, :]  # new arrays (or views of one), as in `_predict_np`
        e, info = self.bound.evaluate_np(x, xs, self.certified_region_np(x))
        return xs, Q, e, info

    def step_rows(self, x: np.ndarray, rows: Sequence[int], right: np.ndarray) -> tuple | None:
        """`step_quantities` for a filter that reads only some rows of the prediction: the model's
        `predict_rows_np` (e.g. a `YawFrameModel`'s), the bound read on those rows.

        Args:
            x: (B, n) float64 states (already validated).
            rows: (r,) state indices, which must include the bound's components.
            right: (B, n, c) directions the sensitivity is multiplied by.

        Returns:
            (xs[:, :, rows] (B, K+1, r), Q[:, :, rows] @ right (B, K+1, r, c), e (B, K+1), info, finite (B,)
            bool: whether `predict_np`'s xs and Q are finite), as `step_quantities` gives them to rounding; or
            None when there is no bound, the model has no `predict_rows_np`, the bound's components are not
            all among the rows, or a periodic coordinate needs a shift (`step_quantities` answers then).
        """
        rows = [int(r) for r in rows]
        if (self.bound is None or not hasattr(self.model, "predict_rows_np")
                or not set(self.bound.components) <= set(rows)):
            return None
        if self._periodic and self._shifts(x) is not None:
            return None
        P, S, finite = self.model.predict_rows_np(x, rows, right)
        xs = np.zeros((*P.shape[:2], x.shape[1]))  # the bound reads its components only
        xs[:, :, rows] = P
        e, info = self.bound.evaluate_np(x, xs, self.certified_region_np(x))
        return P, S, e, info, finite

    def step_one(self, x: np.ndarray, directions: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool, bool] | None:
        """`step_quantities` of one state through the compiled kernels (`kcbf._jit`), as plain numbers: the
        single-robot filter's per-step path (a few Python calls instead of a few dozen).

        Args:
            x: (n,) float64 state, finite (the caller checked it).
            directions: (n, c) C-contiguous float64 directions (the filter's g(x)).

        Returns:
            (xs (K+1, n), Q @ directions (K+1, n, c), e (K+1,), mu, in_region, finite), new arrays: finite
            says whether xs and Q @ directions are; outside the region e and mu are +inf, as
            `step_quantities` gives them. None when the kernels do not serve this controller (kernels off,
            a model other than `KoopmanModel`, a dictionary without a numpy path, a bound the kernel cannot
            evaluate) or the prediction is not finite inside the region: `step_quantities` answers then.
        """
        if type(self.model) is not KoopmanModel or not _jit.enabled():
            return None
        xn = x[None]
        xm, shift = xn, None
        v = x.tolist()
        if self._periodic:  # Python floats; a shift when a periodic coordinate lies beyond the data
            for j, P, a, b, mid in self._periodic:
                if not a <= v[j] <= b:
                    shift = np.zeros(x.shape[0]) if shift is None else shift
                    shift[j] = P * round((v[j] - mid) / P)  # round half to even, as np.round
            if shift is not None:
                xm = xn - shift
        one = self.model.predict_directions_one(xm, directions)
        if one is None:
            return None
        xs, Qd, finite = one
        if shift is not None:
            xs += shift
        in_region = bool(self.backup.certified_region_np(xn)[0])  # `certified_region_np`, one state
        if in_region:
            for j, P, *_ in self._periodic:
                if not abs(v[j]) <= PERIODIC_RANGE * P:
                    in_region = False
        bound = self.bound
        if in_region and bound._box is not None:
            in_region = bool(bound.in_box(xn)[0])
        if not in_region:  # +inf, without touching the anchors (as `ErrorBound.evaluate_np`)
            return xs, Qd, np.full(self.model.K + 1, np.inf), math.inf, False, finite
        b = bound.evaluate_one(x, xs) if finite else None
        if b is None:  # a non-finite prediction, or a bound the kernel cannot evaluate: the general path
            return None
        return xs, Qd, b[0], b[1], True, True

    # ---- persistence -----------------------------------------------------------------------------------
    def state(self) -> dict:
        """The checkpoint's payload (module docstring)."""
        c = self.components
        return {
            "kcbf_version": __version__,
            "components": c,
            "system": c["system"],  # the same records: pickled once, read back as one object
            "backup": c["backup"],
            "dictionary": {**c["dictionary"], "state_dict": self.model.dictionary.state_dict()},
            "koopman": {"A": self.model.A, "C": self.model.C, "CA": self.model.CA, "K": self.model.K,
                        "spectral_radius": self.model.spectral_radius(),
                        "norm_A": float(torch.linalg.matrix_norm(self.model.A, ord=2)),
                        "spectral_radius_dynamic": self.model.spectral_summary()["spectral_radius_dynamic"],
                        "norm_CA": torch.linalg.matrix_norm(self.model.CA, ord=2),  # ||C_x A^k||, k = 0..K
                        "frame": getattr(self.model, "frame", "world"),  # "yaw": kcbf.koopman.frame
                        **({"frame_spec": self.model.frame_spec()}  # the frame's indices
                           if hasattr(self.model, "frame_spec") else {})},
            "Ts": self.Ts, "ts": self.ts,
            "bound": self.bound.state(),
            "margin": None if self.margin is None else self.margin.state(),
            "cfg": self.cfg, "meta": self.meta,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the checkpoint atomically (`save_checkpoint`) and return its path."""
        return save_checkpoint(self.state(), path)


_COMPONENT_KEYS = ("class", "config")  # what `Controller(components=...)` may give for the system and backup
_PLAIN = (str, int, float, bool, type(None))  # what a config may hold (besides dicts, lists and tuples)


def _components(system, backup, dictionary: Dictionary, given: dict) -> dict:
    """`Controller.components`: derived from the objects, with the class and config `given` in their place."""
    if unknown := sorted(set(given) - {"system", "backup"}):
        raise ValueError(f"Controller: components: unknown key(s) {unknown}; known: system, backup")
    out = {}
    for key, obj in (("system", system), ("backup", backup)):
        spec = given.get(key) or {}
        if unknown := sorted(set(spec) - set(_COMPONENT_KEYS)):
            raise ValueError(f"Controller: components.{key}: unknown field(s) {unknown}; known: "
                             f"{', '.join(_COMPONENT_KEYS)}")
        path = class_path(type(obj))
        if spec.get("class", path) != path:
            try:
                same = import_class(spec["class"]) is type(obj)
            except ImportError as exc:
                raise ValueError(f"Controller: components.{key}.class: {exc}") from exc
            if not same:
                raise ValueError(f"Controller: components.{key}.class: {spec['class']} is not the {key}'s "
                                 f"class {path}")
        record = {"class": path, "name": obj.name, "version": obj.version,
                  "config": spec["config"] if "config" in spec else obj.config()}
        for field in ("name", "version"):
            if not isinstance(record[field], str):
                raise ValueError(f"Controller: {key}.{field}: must be a string ({path}.{field}), got "
                                 f"{record[field]!r}")
        if not isinstance(record["config"], dict):
            raise ValueError(f"Controller: {key}.config: must be a dict of constructor keyword arguments, "
                             f"got {type(record['config']).__name__}")
        _check_plain(record["config"], f"{key}.config")
        out[key] = record
    out["dictionary"] = {"class": class_path(type(dictionary)), "spec": dictionary.spec()}
    return out


def _check_plain(value, field: str) -> None:
    """A config value a weights-only load can read back: plain Python values in dicts, lists and tuples."""
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    elif type(value) in _PLAIN:
        return
    else:
        raise ValueError(f"Controller: {field}: {value!r} ({class_path(type(value))}) is not a plain value "
                         f"(dict, list, tuple, str, int, float, bool, None); a checkpoint loaded with "
                         f"weights_only=True cannot hold it (numpy values: .tolist() or float())")
    for k, v in items:
        if type(k) not in _PLAIN:
            raise ValueError(f"Controller: {field}: key {k!r} is not a plain value")
        _check_plain(v, f"{field}[{k!r}]")


def save_checkpoint(payload: dict, path: str | os.PathLike) -> Path:
    """Write a payload (`Controller.state`) as a checkpoint, atomically: the payload pickled (tensors and
    plain values only) with its SHA-256 in a versioned outer record.

    Args:
        payload: the checkpoint's content.
        path: the file to write (its folder is created).

    Returns:
        The path written.
    """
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
    as unsafe, never run. This checks the file's integrity (layout, version, checksum); `check_payload` checks
    what the payload means.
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
    if ver not in READS:
        raise CheckpointError(
            f"checkpoint {path}: format version {ver} is not supported by kcbf {__version__} "
            f"(reads versions {' and '.join(map(str, READS))}); re-export it with a matching kcbf")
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
    return _upgrade_v1(payload, path) if ver == 1 else payload


def _upgrade_v1(p: dict, path: str | os.PathLike) -> dict:
    """A version-1 payload in the version-2 layout: registry names mapped to classes (`_V1_CLASSES`), the
    gated dictionary's base spec wrapped with its class, and the components table added. Version 1 did not
    record a backup's version: every policy kcbf shipped then was at "0"."""
    f = _Fields(path)
    for key in ("system", "backup"):
        entry = f.table(p, key, key)
        name = f.entry(entry, "name", f"{key}.name")
        if name not in _V1_CLASSES[key]:
            f.fail(f"{key}.name", f"unknown {key} {name!r} in a version-1 checkpoint; known: "
                                  f"{sorted(_V1_CLASSES[key])}")
        entry["class"] = _V1_CLASSES[key][name]
    p["backup"].setdefault("version", "0")
    entry = f.table(p, "dictionary", "dictionary")
    cls, spec = _v1_dictionary(f, f.table(entry, "spec", "dictionary.spec"), "dictionary.spec")
    p["dictionary"] = {**entry, "class": cls, "spec": spec}
    p["components"] = {"system": p["system"], "backup": p["backup"],
                       "dictionary": {"class": cls, "spec": spec}}
    return p


def _v1_dictionary(f: _Fields, spec: dict, field: str) -> tuple[str, dict]:
    """The class of a version-1 dictionary spec (its "type") and the spec, a gated one's base wrapped."""
    kind = spec.get("type")
    if kind not in _V1_CLASSES["dictionary"]:
        f.fail(f"{field}.type", f"unknown dictionary type {kind!r} in a version-1 checkpoint; known: "
                                f"{sorted(_V1_CLASSES['dictionary'])}")
    if kind == "gated":
        base_cls, base = _v1_dictionary(f, f.table(spec, "base", f"{field}.base"), f"{field}.base")
        spec = {**spec, "base": {"class": base_cls, "spec": base}}
    return _V1_CLASSES["dictionary"][kind], spec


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


# ---- what the payload means ----------------------------------------------------------------------------
SYMMETRY_KINDS = ("none", "translation", "partial_translation", "se2")
FRAMES = ("world", "yaw")


class _Fields:
    """Typed reads of payload fields, each failure a `CheckpointError` naming the file and the field."""

    def __init__(self, path: str | os.PathLike):
        self.path = path
        self.shapes: dict[str, tuple[int, ...]] = {}

    def fail(self, field: str, msg: str) -> NoReturn:
        raise CheckpointError(f"checkpoint {self.path}: {field}: {msg}")

    def entry(self, d: dict, key: str, field: str):
        if key not in d:
            self.fail(field, "missing (incomplete checkpoint)")
        return d[key]

    def table(self, d: dict, key: str, field: str) -> dict:
        v = self.entry(d, key, field)
        if not isinstance(v, dict):
            self.fail(field, f"must be a dict, got {type(v).__name__}")
        return v

    def string(self, d: dict, key: str, field: str) -> str:
        v = self.entry(d, key, field)
        if not isinstance(v, str):
            self.fail(field, f"must be a string, got {v!r}")
        return v

    def class_path(self, d: dict, key: str, field: str) -> str:
        v = self.entry(d, key, field)
        if not is_class_path(v):
            self.fail(field, f"must be a class path 'package.module.Class', got {v!r}")
        return v

    def integer(self, v, field: str, lo: int | None = None) -> int:
        if isinstance(v, torch.Tensor) and v.numel() == 1 and not (v.is_floating_point() or v.is_complex()):
            v = v.item()
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            self.fail(field, f"must be an integer, got {v!r}")
        if lo is not None and v < lo:
            self.fail(field, f"must be >= {lo}, got {v}")
        return int(v)

    def real(self, v, field: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            self.fail(field, f"must be a number, got {v!r}")
        return float(v)

    def array(self, v, field: str, ndim: int) -> np.ndarray:
        """A real tensor (or nested list) with `ndim` dimensions, as a numpy array: float64, or float32
        without a copy (the first-order sensitivities are stored so)."""
        if isinstance(v, torch.Tensor):
            if v.is_complex():
                self.fail(field, f"must be real, got {v.dtype}")
            keep = v.dtype in (torch.float64, torch.float32)
            a = v.detach().cpu().to(v.dtype if keep else torch.float64).numpy()
        else:
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                self.fail(field, f"must be a numeric array, got {type(v).__name__}")
        if a.ndim != ndim:
            self.fail(field, f"must have {ndim} dimension(s), got shape {a.shape}")
        self.shapes[field] = a.shape
        return a

    def shape(self, a: np.ndarray, field: str, expected: tuple[int, ...], meaning: str) -> None:
        if a.shape != expected:
            self.fail(field, f"expected shape {expected} ({meaning}), got {a.shape}")

    def values(self, a: np.ndarray, field: str, lo: float | None = None, strict: bool = False,
               allow_inf: bool = False) -> None:
        """Every entry finite (or infinite where allowed; NaN never) and >= lo (> lo when strict)."""
        bad = np.isnan(a) if allow_inf else ~np.isfinite(a)
        cond = "not NaN" if allow_inf else "finite"
        if lo is not None:
            cond += f" and {'>' if strict else '>='} {lo:g}"
        if bad.any():
            self.fail(field, f"must be {cond} (has {a[bad].flat[0]})")
        if lo is not None and a.size and (a.min() <= lo if strict else a.min() < lo):
            self.fail(field, f"must be {cond} (min {a.min():g})")

    def indices(self, v, field: str, size: int, of: str) -> list[int]:
        """A non-empty list of distinct integers in [0, size)."""
        if isinstance(v, torch.Tensor):
            if v.is_floating_point() or v.is_complex() or v.dim() != 1:
                self.fail(field, f"must be a list of integers, got {_describe(v)}")
            v = v.tolist()
        if not isinstance(v, list | tuple) or not v:
            self.fail(field, f"must be a non-empty list of indices, got {v!r}")
        out = [self.integer(c, field) for c in v]
        if min(out) < 0 or max(out) >= size:
            self.fail(field, f"indices {out} must lie in [0, {size}) ({of})")
        if len(set(out)) != len(out):
            self.fail(field, f"indices {out} repeat")
        return out

    def agree(self, symbol: str, values: dict[str, int]) -> int:
        """The size several fields must share (n, D or K), or a failure naming the odd ones out."""
        counts = Counter(values.values()).most_common()
        if len(counts) == 1:
            return counts[0][0]
        if counts[0][1] == counts[1][1]:
            said = ", ".join(f"{f} {symbol} = {v}" for f, v in values.items())
            self.fail(", ".join(values), f"disagree on {symbol}: {said}")
        top = counts[0][0]
        bad = [f for f, v in values.items() if v != top]
        good = [f for f, v in values.items() if v == top]
        shape = f" (shape {self.shapes[bad[0]]})" if bad[0] in self.shapes else ""
        self.fail(", ".join(bad),
                  f"{symbol} = {values[bad[0]]}{shape}, but {', '.join(good)} have {symbol} = {top}")


def check_payload(p: dict, path: str | os.PathLike) -> None:
    """Check what a verified payload means before anything is built from it.

    The checksum only says that the file is what was written. This says that it can be used: the system,
    backup and dictionary are recorded as class paths ("a.b.C"), with string names and versions and a dict
    config (the dictionary: a dict spec, a gated one's base recorded likewise), the components table holds the
    same records, every size agrees (state n, features D, horizon K), indices lie in the state, times are
    positive and the sampling period an integer multiple of the inner step, and the bound's constants are
    finite and non-negative (a negative gain would make the certified bound negative). Infinities stay
    allowed where they are meaningful (the conformal margins of a region without enough calibration data,
    unbounded sides of the margins' regions and support box, an unlimited `ood_distance`).

    Args:
        p: the payload, as `read_checkpoint` returns it.
        path: the checkpoint file, for the messages.

    Raises:
        CheckpointError: naming the file and the first field found wrong.
    """
    f = _Fields(path)
    for key in ("components", "system", "backup", "dictionary", "koopman", "bound"):
        f.table(p, key, key)
    Ts, ts = f.real(f.entry(p, "Ts", "Ts"), "Ts"), f.real(f.entry(p, "ts", "ts"), "ts")
    for name, v in (("Ts", Ts), ("ts", ts)):
        if not (math.isfinite(v) and v > 0):
            f.fail(name, f"must be a finite time > 0 (s), got {v}")
    ratio = Ts / ts
    if not math.isfinite(ratio) or round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        f.fail("Ts", f"must be an integer multiple of ts = {ts:g} s, got Ts = {Ts:g} s ({ratio:.12g} steps)")

    for key in ("system", "backup"):
        f.class_path(p[key], "class", f"{key}.class")
        f.string(p[key], "name", f"{key}.name")
        f.string(p[key], "version", f"{key}.version")
        f.table(p[key], "config", f"{key}.config")
    _check_dictionary(f, p["dictionary"])
    _check_components(f, p)

    kp, b = p["koopman"], p["bound"]
    A = f.array(f.entry(kp, "A", "koopman.A"), "koopman.A", 2)
    C = f.array(f.entry(kp, "C", "koopman.C"), "koopman.C", 2)
    CA = f.array(f.entry(kp, "CA", "koopman.CA"), "koopman.CA", 3)
    K = f.integer(f.entry(kp, "K", "koopman.K"), "koopman.K", lo=1)
    if kp.get("frame", "world") not in FRAMES:
        f.fail("koopman.frame", f"unknown prediction frame {kp['frame']!r} ({' | '.join(FRAMES)})")
    sym = f.table(b, "symmetry", "bound.symmetry")
    anchors = f.array(f.entry(b, "anchors", "bound.anchors"), "bound.anchors", 2)
    rel = f.array(f.entry(b, "rel_future", "bound.rel_future"), "bound.rel_future", 3)
    gains = f.array(f.entry(b, "gains", "bound.gains"), "bound.gains", 2)
    jump = f.array(f.entry(b, "jump", "bound.jump"), "bound.jump", 1)
    fo, margin = b.get("first_order"), p.get("margin")
    if fo is not None and not isinstance(fo, dict):
        f.fail("bound.first_order", f"must be a dict, got {type(fo).__name__}")
    if margin is not None and not isinstance(margin, dict):
        f.fail("margin", f"must be a dict, got {type(margin).__name__}")

    sym_n = f.integer(f.entry(sym, "n", "bound.symmetry.n"), "bound.symmetry.n")
    n = f.agree("n", {"koopman.C": C.shape[0], "koopman.CA": CA.shape[1], "bound.anchors": anchors.shape[1],
                      "bound.symmetry.n": sym_n})
    if A.shape[0] != A.shape[1]:
        f.fail("koopman.A", f"must be square (D, D), got shape {A.shape}")
    f.agree("D", {"koopman.A": A.shape[0], "koopman.C": C.shape[1], "koopman.CA": CA.shape[2]})
    steps = {"koopman.K": K, "koopman.CA": CA.shape[0] - 1, "bound.rel_future": rel.shape[1] - 1,
             "bound.gains": gains.shape[0] - 1, "bound.jump": jump.shape[0] - 1}
    if fo is not None:
        M = f.array(f.entry(fo, "M", "bound.first_order.M"), "bound.first_order.M", 1)
        steps["bound.first_order.M"] = M.shape[0] - 1
    if margin is not None:
        sigma = f.array(f.entry(margin, "sigma", "margin.sigma"), "margin.sigma", 3)
        steps["margin.sigma"] = sigma.shape[2] - 1
    f.agree("K", steps)
    for field, a in (("koopman.A", A), ("koopman.C", C), ("koopman.CA", CA)):  # shapes agree: n, D, K
        f.values(a, field)

    comps = f.indices(f.entry(b, "components", "bound.components"), "bound.components", n, f"the {n} states")
    symmetry = _check_symmetry(f, sym, n, comps)
    c, N = len(symmetry.distance_coords), anchors.shape[0]
    if N < 1:
        f.fail("bound.anchors", "needs at least one anchor, got none")
    f.shape(rel, "bound.rel_future", (N, K + 1, len(comps)), "anchors x (K+1) x components")
    f.shape(gains, "bound.gains", (K + 1, c), "(K+1) x distance coordinates of the symmetry")
    for field, a in (("bound.anchors", anchors), ("bound.rel_future", rel)):
        f.values(a, field)
    for field, a in (("bound.gains", gains), ("bound.jump", jump)):
        f.values(a, field, lo=0)
    if not isinstance(f.entry(b, "gains_certified", "bound.gains_certified"), bool):
        f.fail("bound.gains_certified", f"must be true or false, got {b['gains_certified']!r}")
    f.integer(f.entry(b, "n_candidates", "bound.n_candidates"), "bound.n_candidates", lo=1)
    ood = np.array([f.real(f.entry(b, "ood_distance", "bound.ood_distance"), "bound.ood_distance")])
    f.values(ood, "bound.ood_distance", lo=0, allow_inf=True)
    groups = b.get("groups")
    if groups is not None:
        if not isinstance(groups, dict):
            f.fail("bound.groups", f"must be a dict, got {type(groups).__name__}")
        for g, idx in groups.items():
            f.indices(idx, f"bound.groups.{g}", len(comps), f"indices into the {len(comps)} bound components")
    if fo is not None:
        _check_first_order(f, fo, N, K, len(comps), c)
    _check_kind(f, b, n, c)
    if margin is not None:
        _check_margin(f, margin, n, K)


def _check_kind(f: _Fields, b: dict, n: int, c: int) -> None:
    """The bound's certificate kind (`kcbf.bounds.kinds`) and what it rests on. Checkpoints written before
    kinds were recorded have none of these fields (their kind: certified if gains_certified else estimated).
    An unknown kind, a gains' kind that contradicts gains_certified, a pac record whose sample count does not
    give its eps at its beta, a region box or search weights of the wrong shape, all fail. The bound's own
    kind is recomputed on load from its parts (gains_kind, and "estimated" with a first-order term), so a
    stored "kind" can never make a bound stronger than its parts."""
    gk, kind = b.get("gains_kind"), b.get("kind")
    for field, v in (("bound.kind", kind), ("bound.gains_kind", gk)):
        if v is not None and v not in BOUND_KINDS:
            f.fail(field, f"must be one of {', '.join(BOUND_KINDS)}, got {v!r}")
    gk = gk if gk is not None else kind if kind is not None else legacy_kind(b["gains_certified"])
    if b["gains_certified"] != (gk == "certified"):
        f.fail("bound.gains_certified", f"{b['gains_certified']} contradicts the gains' kind {gk!r}")
    a = b.get("assumptions", {})
    if not isinstance(a, dict):
        f.fail("bound.assumptions", f"must be a dict, got {type(a).__name__}")
    if gk == "pac":
        _check_pac_record(f, a, "bound.assumptions")
    if b.get("region_box") is not None:
        box = f.array(b["region_box"], "bound.region_box", 2)
        f.shape(box, "bound.region_box", (2, n), "lo and hi of every state coordinate")
        f.values(box, "bound.region_box", allow_inf=True)
        if (box[0] > box[1]).any():
            f.fail("bound.region_box", "needs lo <= hi in every coordinate")
    if b.get("pac_box") is not None:  # a PAC check of the whole bound (kcbf.bounds.pac_check)
        v = b["pac_box"]
        several = getattr(v, "ndim", np.ndim(v)) == 3  # (2, m, n): m boxes
        box = f.array(v, "bound.pac_box", 3 if several else 2)
        m = box.shape[1] if several else 1
        f.shape(box, "bound.pac_box", (2, m, n) if several else (2, n), "lo and hi of every state coordinate"
                + (" of each box" if several else ""))
        f.values(box, "bound.pac_box")
        if (box[0] > box[1]).any():
            f.fail("bound.pac_box", "needs lo <= hi in every coordinate")
        rec = a.get("pac_check") if isinstance(a, dict) else None
        if not isinstance(rec, dict):
            f.fail("bound.assumptions.pac_check", "a bound with a pac_box needs the check's record")
        _check_pac_record(f, rec, "bound.assumptions.pac_check")
        if several:  # one record per box (kcbf.bounds.pac_check.combine_checks)
            checks = rec.get("checks")
            if not isinstance(checks, list) or len(checks) != m:
                f.fail("bound.assumptions.pac_check.checks", f"needs one record per box ({m}), got "
                       f"{len(checks) if isinstance(checks, list) else type(checks).__name__}")
            for i, r in enumerate(checks):
                if not isinstance(r, dict):
                    f.fail(f"bound.assumptions.pac_check.checks.{i}", "must be a record")
                _check_pac_record(f, r, f"bound.assumptions.pac_check.checks.{i}")
    if b.get("search_weights") is not None:
        w = f.array(b["search_weights"], "bound.search_weights", 1)
        f.shape(w, "bound.search_weights", (c,), "distance coordinates of the symmetry")
        f.values(w, "bound.search_weights", lo=0, strict=True)


def _check_pac_record(f: _Fields, a: dict, key: str) -> None:
    """A pac record (gains or a whole-bound check): eps and beta in (0, 1), and enough samples for them."""
    eps = f.real(f.entry(a, "eps", f"{key}.eps"), f"{key}.eps")
    beta = f.real(f.entry(a, "beta", f"{key}.beta"), f"{key}.beta")
    for field, v in ((f"{key}.eps", eps), (f"{key}.beta", beta)):
        if not 0 < v < 1:
            f.fail(field, f"must lie in (0, 1), got {v}")
    N = f.integer(f.entry(a, "n_samples", f"{key}.n_samples"), f"{key}.n_samples")
    least = scenario_sample_size(eps, beta)
    if N < least:
        f.fail(f"{key}.n_samples", f"{N} samples do not give eps = {eps:g} at beta = {beta:g} "
               f"(needs >= {least})")


def _check_dictionary(f: _Fields, entry: dict) -> None:
    _dictionary_chain(f, entry)
    for key, v in f.table(entry, "state_dict", "dictionary.state_dict").items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            f.values(f.array(v, f"dictionary.state_dict.{key}", v.dim()), f"dictionary.state_dict.{key}")


def _dictionary_chain(f: _Fields, entry: dict) -> list[tuple[str, str]]:
    """(field, class path) of the dictionary and of the base each gated dictionary wraps, outermost first."""
    chain, field = [], "dictionary"
    while True:
        cls = f.class_path(entry, "class", f"{field}.class")
        spec = f.table(entry, "spec", f"{field}.spec")
        chain.append((field, cls))
        if cls != _GATED:
            return chain
        field = f"{field}.spec.base"
        entry = f.table(spec, "base", field)


def _check_components(f: _Fields, p: dict) -> None:
    """The components table is the record of the system, backup and dictionary entries (the same values)."""
    comps = p["components"]
    records = {"system": p["system"], "backup": p["backup"],
               "dictionary": {k: p["dictionary"][k] for k in ("class", "spec")}}
    for key, record in records.items():
        diff = _difference(record, f.table(comps, key, f"components.{key}"), key)
        if diff is not None:
            where, a, b = diff
            f.fail(f"components.{key}", f"disagrees with {key}: {where} is {b!r} there, {a!r} in {key}")


class _Missing:
    def __repr__(self) -> str:
        return "missing"


_MISSING = _Missing()


def _difference(a, b, where: str) -> tuple[str, object, object] | None:
    """The first place where two plain values differ, as (where, a there, b there), or None when they are the
    same: numbers by value with no tolerance (1 == 1.0, bools only equal bools), lists equal to tuples."""
    if a is b:
        return None
    if isinstance(a, dict) and isinstance(b, dict):
        for k in [*a, *(k for k in b if k not in a)]:
            here = f"{where}[{k!r}]"
            if k not in a or k not in b:
                return here, a.get(k, _MISSING), b.get(k, _MISSING)
            if (diff := _difference(a[k], b[k], here)) is not None:
                return diff
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return f"len({where})", len(a), len(b)
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            if (diff := _difference(u, v, f"{where}[{i}]")) is not None:
                return diff
        return None
    if isinstance(a, bool) or isinstance(b, bool):
        same = type(a) is type(b) and a == b
    elif isinstance(a, numbers.Real) and isinstance(b, numbers.Real):
        same = a == b
    else:
        same = type(a) is type(b) and (a == b) is True  # an array's == is not True: different
    return None if same else (where, a, b)


def _check_symmetry(f: _Fields, sym: dict, n: int, comps: list[int]):
    """The symmetry's coordinates lie in the state and bound what the bound bounds; returns it, rebuilt."""
    kind = sym.get("kind")
    if kind not in SYMMETRY_KINDS:
        f.fail("bound.symmetry.kind", f"unknown kind {kind!r}; known: {', '.join(SYMMETRY_KINDS)}")
    states = f"the {n} states"
    field = "bound.symmetry.components"
    scomps = f.indices(f.entry(sym, "components", field), field, n, states)
    if scomps != comps:
        f.fail("bound.symmetry.components", f"{scomps} differ from bound.components {comps}")
    if kind == "partial_translation":
        field = "bound.symmetry.translated"
        moved = f.indices(f.entry(sym, "translated", field), field, n, states)
        if not set(moved) <= set(comps):
            f.fail("bound.symmetry.translated", f"{moved} must be bound components {comps}")
    if kind == "se2":
        heading = f.integer(f.entry(sym, "heading", "bound.symmetry.heading"), "bound.symmetry.heading")
        if not 0 <= heading < n or heading in comps:
            f.fail("bound.symmetry.heading", f"{heading} must be a state index in [0, {n}) outside {comps}")
    periods = sym.get("periods", {})
    if not isinstance(periods, dict):
        f.fail("bound.symmetry.periods", f"must be a dict, got {type(periods).__name__}")
    for j, P in periods.items():
        field = f"bound.symmetry.periods.{j}"
        if not (str(j).isdigit() and int(j) < n):
            f.fail(field, f"{j!r} is not a state index in [0, {n})")
        f.values(np.array([f.real(P, field)]), field, lo=0)
    try:
        return make_symmetry(sym)
    except (KeyError, TypeError, ValueError) as exc:
        f.fail("bound.symmetry", f"cannot rebuild it ({exc})")


def _check_first_order(f: _Fields, fo: dict, N: int, K: int, p: int, c: int) -> None:
    """The first-order flow term: index (N1,) into the anchors, S (N1, K+1, p, c), M (K+1,), weights (c,)."""
    raw = f.entry(fo, "index", "bound.first_order.index")
    if isinstance(raw, torch.Tensor) and raw.is_floating_point():
        f.fail("bound.first_order.index", f"must hold integers, got {raw.dtype}")
    index = f.array(raw, "bound.first_order.index", 1)
    if not np.array_equal(index, np.round(index)):
        f.fail("bound.first_order.index", "must hold integers")
    if index.size < 1:
        f.fail("bound.first_order.index", "needs at least one anchor, got none")
    if index.min() < 0 or index.max() >= N:
        f.fail("bound.first_order.index", f"must lie in [0, {N}) (the anchors), got [{index.min():g}, "
                                          f"{index.max():g}]")
    S = f.array(f.entry(fo, "S", "bound.first_order.S"), "bound.first_order.S", 4)
    f.shape(S, "bound.first_order.S", (index.size, K + 1, p, c),
            "index x (K+1) x components x distance coordinates")
    f.values(S, "bound.first_order.S")
    f.values(f.array(fo["M"], "bound.first_order.M", 1), "bound.first_order.M", lo=0)
    w = f.array(f.entry(fo, "weights", "bound.first_order.weights"), "bound.first_order.weights", 1)
    f.shape(w, "bound.first_order.weights", (c,), "distance coordinates of the symmetry")
    f.values(w, "bound.first_order.weights", lo=0, strict=True)


def _check_margin(f: _Fields, m: dict, n: int, K: int) -> None:
    """Conformal margins (`kcbf.bounds.conformal.ConformalMargin.state`): only what is certainly wrong fails
    (NaN, negative scales or quantiles, indices outside the state); +inf is a legitimate margin (a region
    with too few calibration windows), +-inf a legitimate side of a region or of the support box."""
    if m.get("kind") != ConformalMargin.kind:
        f.fail("margin.kind", f"must be {ConformalMargin.kind!r}, got {m.get('kind')!r}")
    level = f.real(f.entry(m, "level", "margin.level"), "margin.level")
    if not 0 < level < 1:
        f.fail("margin.level", f"must lie in (0, 1), got {level}")
    groups = f.table(m, "groups", "margin.groups")
    states = f"the {n} states"
    for g, spec in groups.items():
        spec = spec if isinstance(spec, dict) else {"components": spec}
        field = f"margin.groups.{g}.components"
        f.indices(f.entry(spec, "components", field), field, n, states)
    regions = f.entry(m, "regions", "margin.regions")
    if not isinstance(regions, list) or not regions:
        f.fail("margin.regions", f"must be a non-empty list, got {regions!r}")
    for r, reg in enumerate(regions):
        box = reg.get("box", {}) if isinstance(reg, dict) else None
        if not isinstance(box, dict):
            f.fail(f"margin.regions[{r}]", f"must be a dict with a box dict, got {reg!r}")
        for j, lim in box.items():
            field = f"margin.regions[{r}].box.{j}"
            if not (str(j).isdigit() and int(j) < n):
                f.fail(field, f"{j!r} is not a state index in [0, {n})")
            f.shape(f.array(lim, field, 1), field, (2,), "lo, hi")
            f.values(f.array(lim, field, 1), field, allow_inf=True)
    R, G = len(regions), len(groups)
    sigma = f.array(m["sigma"], "margin.sigma", 3)
    f.shape(sigma, "margin.sigma", (R, G, K + 1), "regions x groups x (K+1)")
    f.values(sigma, "margin.sigma", lo=0, allow_inf=True)
    q = f.array(f.entry(m, "q", "margin.q"), "margin.q", 1)
    f.shape(q, "margin.q", (R,), "regions")
    f.values(q, "margin.q", lo=0, allow_inf=True)
    n_cal = f.array(f.entry(m, "n_cal", "margin.n_cal"), "margin.n_cal", 1)
    f.shape(n_cal, "margin.n_cal", (R,), "regions")
    f.values(n_cal, "margin.n_cal", lo=0)
    if m.get("support") is not None:
        support = f.array(m["support"], "margin.support", 2)
        f.shape(support, "margin.support", (2, n), "lo, hi x states")
        f.values(support, "margin.support", allow_inf=True)
    if m.get("local") is not None:
        _check_local(f, m["local"], n, R)


def _check_local(f: _Fields, lc: dict, n: int, R: int) -> None:
    """The local difficulty of the margins: a ridge fit per region, or the k nearest calibration windows."""
    if not isinstance(lc, dict):
        f.fail("margin.local", f"must be a dict, got {type(lc).__name__}")
    scale = f.array(f.entry(lc, "scale", "margin.local.scale"), "margin.local.scale", 1)
    f.shape(scale, "margin.local.scale", (n,), "states")
    f.values(scale, "margin.local.scale", lo=0, strict=True)
    kind = lc.get("kind", "knn")
    if kind == "ridge":
        coords = f.indices(f.entry(lc, "coords", "margin.local.coords"), "margin.local.coords", n,
                           f"the {n} states")
        mean = f.array(f.entry(lc, "mean", "margin.local.mean"), "margin.local.mean", 1)
        f.shape(mean, "margin.local.mean", (n,), "states")
        weights = f.array(f.entry(lc, "weights", "margin.local.weights"), "margin.local.weights", 2)
        f.shape(weights, "margin.local.weights", (R, 1 + 2 * len(coords)), "regions x [1, s, s^2]")
        log_range = f.array(f.entry(lc, "log_range", "margin.local.log_range"), "margin.local.log_range", 2)
        f.shape(log_range, "margin.local.log_range", (R, 2), "regions x lo, hi")
        for field, a in (("margin.local.mean", mean), ("margin.local.weights", weights),
                         ("margin.local.log_range", log_range)):
            f.values(a, field)
    elif kind == "knn":
        f.integer(f.entry(lc, "k", "margin.local.k"), "margin.local.k", lo=1)
        f.values(np.array([f.real(f.entry(lc, "floor", "margin.local.floor"), "margin.local.floor")]),
                 "margin.local.floor", lo=0)
        states = f.entry(lc, "states", "margin.local.states")
        scores = f.entry(lc, "scores", "margin.local.scores")
        for field, v in (("margin.local.states", states), ("margin.local.scores", scores)):
            if not isinstance(v, list) or len(v) != R:
                f.fail(field, f"must be a list of {R} arrays (one per region), got {_describe(v)}")
        for r in range(R):
            xs = f.array(states[r], f"margin.local.states[{r}]", 2)
            f.shape(xs, f"margin.local.states[{r}]", (xs.shape[0], n), "windows x states")
            f.values(xs, f"margin.local.states[{r}]")
            sc = f.array(scores[r], f"margin.local.scores[{r}]", 1)
            f.shape(sc, f"margin.local.scores[{r}]", (xs.shape[0],), "one per window")
            f.values(sc, f"margin.local.scores[{r}]", lo=0, allow_inf=True)
    else:
        f.fail("margin.local.kind", f"must be ridge or knn, got {kind!r}")


_BASES = {"system": ControlAffineSystem, "backup": BackupPolicy, "dictionary": Dictionary}


def _resolve(cls_path: str, field: str, path: str | os.PathLike, allow_imports: bool, base: type,
             instead: str) -> type:
    """The class a checkpoint names: imported when it is part of kcbf or imports are allowed.

    Args:
        cls_path: "package.module.QualName".
        field: the payload field naming it, for the messages ("system", "dictionary.spec.base").
        base: the class it must derive from.
        instead: the other way to load it, for the message when it may not be imported.
    """
    if not (cls_path.startswith("kcbf.") or allow_imports):
        raise CheckpointError(f"checkpoint {path}: {field} class {cls_path} is not part of kcbf; pass "
                              f"allow_imports=True to import it{instead}")
    try:
        cls = import_class(cls_path)
    except ImportError as exc:
        raise CheckpointError(f"checkpoint {path}: {field}.class: cannot import {cls_path}: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise CheckpointError(f"checkpoint {path}: {field}.class: {cls_path} is not a {base.__name__} class")
    return cls


def _component(p: dict, key: str, path: str | os.PathLike, passed, allow_imports: bool, *args):
    """The checkpoint's system or backup ("system" | "backup"): `passed` when given (checked against the
    record), else its class rebuilt as ``cls(*args, **config)`` with the name and version it records."""
    entry = p[key]
    if passed is not None:
        _check_passed(passed, entry, key, path)
        return passed
    shown = "system, ..." if key == "backup" else "..."
    instead = f", or {key}={entry['class'].rpartition('.')[2]}({shown}) (the same class, version and config)"
    cls = _resolve(entry["class"], key, path, allow_imports, _BASES[key], instead)
    try:
        obj = cls(*args, **entry["config"])
    except Exception as exc:  # the class's own validation, whatever it raises
        raise CheckpointError(f"checkpoint {path}: {key}.config: cannot rebuild {entry['class']} "
                              f"({type(exc).__name__}: {exc})") from exc
    what = "dynamics" if key == "system" else "policy"
    if obj.version != entry["version"]:
        raise CheckpointError(f"checkpoint {path}: {key}.version: made for {entry['class']} {what} version "
                              f"{entry['version']!r}, the class is at version {obj.version!r} now")
    if obj.name != entry["name"]:
        raise CheckpointError(f"checkpoint {path}: {key}.name: made for a {key} named {entry['name']!r}, "
                              f"{entry['class']} names itself {obj.name!r} now")
    return obj


def _check_passed(obj, entry: dict, key: str, path: str | os.PathLike) -> None:
    """An object passed to `load_controller` is the checkpoint's: the same class, name, version and config
    (compared exactly, lists equal to tuples)."""
    said = f"checkpoint {path}: {key}: the {key} passed"
    if (got := class_path(type(obj))) != entry["class"]:
        raise CheckpointError(f"{said} is a {got}, the checkpoint's is a {entry['class']}")
    for attr in ("name", "version"):
        if (v := getattr(obj, attr)) != entry[attr]:
            raise CheckpointError(f"{said} has {attr} {v!r}, the checkpoint's has {attr} {entry[attr]!r}")
    if (diff := _difference(entry["config"], obj.config(), "config")) is not None:
        where, stored, given = diff
        raise CheckpointError(f"{said} has a different config: {where} is {given!r}, the checkpoint's "
                              f"{stored!r}")


def _dictionary(entry: dict, path: str | os.PathLike, allow_imports: bool) -> Dictionary:
    """The checkpoint's dictionary, ``cls.from_spec(spec)`` with its state_dict; every class it names (a
    gated dictionary's base too) is resolved before any is built."""
    instead = " (a dictionary cannot be passed instead: the checkpoint holds its trained tensors)"
    classes = [_resolve(c, field, path, allow_imports, Dictionary, instead)
               for field, c in _dictionary_chain(_Fields(path), entry)]
    try:
        d = classes[0].from_spec(entry["spec"])
        d.load_state_dict(entry["state_dict"])
    except Exception as exc:  # a spec the class refuses, a state_dict that does not fit (RuntimeError)
        raise CheckpointError(f"checkpoint {path}: dictionary: cannot rebuild {entry['class']} "
                              f"({type(exc).__name__}: {exc})") from exc
    return d.to(torch.float64)


def load_controller(path: str | os.PathLike, *, allow_imports: bool = False,
                    system: ControlAffineSystem | str | None = None,
                    backup: BackupPolicy | None = None) -> Controller:
    """Rebuild a `Controller` from a checkpoint.

    The file is verified (`read_checkpoint`) and its content checked (`check_payload`) before anything is
    built from it; the objects it rebuilds must then agree with the arrays.

    Each component is recorded as its class ("package.module.QualName"), name, version and config
    (module docstring). A class that is part of kcbf is imported and rebuilt. A class from outside kcbf (a
    user's robot) is imported only with ``allow_imports=True`` (its module must be importable: the current
    directory or PYTHONPATH), or not at all when the object is passed: ``system=MyRobot(...)``,
    ``backup=MyBackup(system, ...)``. A passed object must be the checkpoint's: the same class, name,
    version and config (``obj.config()`` equal to the stored one, numbers exactly), else `CheckpointError`
    says what differs; with only a backup passed, its ``backup.system`` is the system passed. A dictionary
    class from outside kcbf needs ``allow_imports=True``: a dictionary is rebuilt from its spec and the
    checkpoint's trained tensors, never passed.

    Args:
        path: the checkpoint file.
        allow_imports: import the modules outside kcbf that the checkpoint names (their code runs; see the
            module docstring on import safety).
        system: the system object to use (checked against the record), or a system name the checkpoint must
            be for (the older form; the system is then rebuilt).
        backup: the backup policy object to use (checked against the record); it must drive the system
            used (``backup.system``).

    Returns:
        The controller.

    Raises:
        CheckpointError: naming the file and, for bad content, the field; for a class it may not import,
            the class and both ways to load it.
    """
    p = read_checkpoint(path)
    check_payload(p, path)
    n, D = int(p["bound"]["symmetry"]["n"]), len(p["koopman"]["A"])  # sizes check_payload agreed on
    if isinstance(system, str):
        if p["system"]["name"] != system:
            raise CheckpointError(f"checkpoint {path}: trained for system {p['system']['name']!r}, not "
                                  f"{system!r}")
        system = None
    if system is None and backup is not None:
        system = getattr(backup, "system", None)
    sys_obj = _component(p, "system", path, system, allow_imports)
    if sys_obj.n != n:
        raise CheckpointError(
            f"checkpoint {path}: system.config: gives a {sys_obj.n}-state {p['system']['class']}, the"
            f" checkpoint's arrays have n = {n}")
    if backup is not None and getattr(backup, "system", None) is not sys_obj:
        raise CheckpointError(f"checkpoint {path}: backup: the backup passed does not drive the system "
                              f"passed (backup.system is another object); build it as "
                              f"backup={type(backup).__name__}(system, ...)")
    backup = _component(p, "backup", path, backup, allow_imports, sys_obj)
    dictionary = _dictionary(p["dictionary"], path, allow_imports)
    if (dictionary.n, dictionary.D) != (n, D):
        raise CheckpointError(
            f"checkpoint {path}: dictionary.spec: lifts n = {dictionary.n} states to D = {dictionary.D} "
            f"features, the checkpoint's arrays have n = {n}, D = {D}")
    try:
        kp = p["koopman"]
        model = KoopmanModel(dictionary, kp["A"], int(kp["K"]))
        if kp.get("frame", "world") == "yaw":  # its stored indices; older checkpoints: the system's yaw frame
            spec = kp.get("frame_spec")
            model = frame_model(model, sys_obj, "yaw") if spec is None else model_from_frame_spec(model, spec)
        b = p["bound"]
        box = b.get("region_box")
        bound = ErrorBound(b["components"], make_symmetry(b["symmetry"]), b["anchors"], b["rel_future"],
                           b["gains"], b["jump"], b["gains_certified"], backup.certified_region,
                           n_candidates=b["n_candidates"], ood_distance=b["ood_distance"],
                           prop2=b.get("prop2"), first_order=b.get("first_order"), groups=b.get("groups"),
                           kind=b.get("gains_kind", b.get("kind")), assumptions=b.get("assumptions"),
                           region_box=None if box is None else (box[0], box[1]),
                           search_weights=b.get("search_weights"),
                           pac_box=None if b.get("pac_box") is None else (b["pac_box"][0], b["pac_box"][1]))
        margin = ConformalMargin.from_state(p["margin"]) if p.get("margin") is not None else None
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: incomplete or inconsistent content ({exc!r})") from exc
    built = {key: {"class": p[key]["class"], "config": p[key]["config"]} for key in ("system", "backup")}
    return Controller(sys_obj, backup, model, bound, p["Ts"], p["ts"], p.get("cfg"), p.get("meta"),
                      margin=margin, components=built)
