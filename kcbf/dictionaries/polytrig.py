"""Products of monomials and one sine/cosine factor, with analytic Jacobians and interval Lipschitz bounds.

Each feature is  phi_i(x) = prod_j x_j^{E_ij} * T_i(x_{a_i}),  T_i in {1, cos, sin}.
The paper's Dubins dictionary (21 functions) and generic monomial/trigonometric dictionaries are instances.

Lipschitz bound on a box B = [lo, hi]: for every entry, |d phi_i / d x_j| <= M_ij on B, computed from
|x_j| <= max(|lo_j|, |hi_j|) and |sin|, |cos| <= 1. Since the spectral norm is monotone on entrywise
non-negative matrices, ||J(x)||_2 <= || |J(x)| ||_2 <= ||M||_2 for all x in B, and B is convex, so
L = ||M||_2 is a certified Lipschitz constant of phi on B (w.r.t. the Euclidean norm).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike

from kcbf import _jit
from kcbf.dictionaries.base import Dictionary

_TRIG = {"none": 0, "cos": 1, "sin": 2}


class PolyTrigDictionary(Dictionary):
    """Features phi_i(x) = prod_j x_j^E_ij times one optional cos or sin of a coordinate.

    Args:
        exponents: (D, n) non-negative integer exponents E.
        trig: length-D list of "none" | "cos" | "sin".
        trig_coord: length-D list of the coordinate inside the trig factor (ignored for "none").
        names: optional feature names.

    Raises:
        ValueError: exponents not a (D, n) array of non-negative integers, no feature that is each state
            coordinate itself, bad trig kinds or coordinates.
    """

    def __init__(
        self,
        exponents: ArrayLike,
        trig: Sequence[str],
        trig_coord: Sequence[int],
        names: Sequence[str] | None = None,
    ):
        super().__init__()
        E = torch.as_tensor(np.asarray(exponents), dtype=torch.float64)
        if E.ndim != 2 or bool((E < 0).any()) or bool((E != E.round()).any()):
            raise ValueError("dictionary: exponents must be a (D, n) array of non-negative integers")
        self.D, self.n = E.shape
        if len(trig) != self.D or len(trig_coord) != self.D:
            raise ValueError("dictionary: trig and trig_coord need one entry per feature")
        bad = [t for t in trig if t not in _TRIG]
        if bad:
            raise ValueError(f"dictionary: unknown trig kind {bad[0]!r}; use none, cos or sin")
        self.register_buffer("E", E)
        self.register_buffer("kind", torch.tensor([_TRIG[t] for t in trig], dtype=torch.long))
        self.register_buffer("tcoord", torch.tensor([int(c) for c in trig_coord], dtype=torch.long))
        self.names = list(names) if names is not None else [f"phi{i}" for i in range(self.D)]
        # exponents of d/dx_j: (D, n, n) = E - e_j (clipped), with factor E_ij
        eye = torch.eye(self.n, dtype=torch.float64)
        self.register_buffer("dE", torch.clamp(E[:, None, :] - eye[None], min=0.0))
        idx = []
        for j in range(self.n):
            target = eye[j]
            hits = [i for i in range(self.D) if bool((E[i] == target).all()) and trig[i] == "none"]
            if not hits:
                raise ValueError(
                    f"dictionary: the state coordinate x{j} itself must be a feature (C_x exact)"
                )
            idx.append(hits[0])
        self.register_buffer("_state_index", torch.tensor(idx, dtype=torch.long))

    @property
    def state_index(self) -> torch.Tensor:
        return self._state_index

    def _trig(self, x: torch.Tensor):
        a = x[:, self.tcoord]  # (B, D)
        c, s = torch.cos(a), torch.sin(a)
        one = torch.ones_like(a)
        k = self.kind
        T = torch.where(k == 1, c, torch.where(k == 2, s, one))
        dT = torch.where(k == 1, -s, torch.where(k == 2, c, torch.zeros_like(a)))
        return T, dT

    def _mono(self, x: torch.Tensor) -> torch.Tensor:
        return torch.prod(x[:, None, :] ** self.E[None], dim=-1)  # (B, D)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        T, _ = self._trig(x)
        return self._mono(x) * T

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        mono = self._mono(x)
        T, dT = self._trig(x)
        dmono = self.E[None] * torch.prod(x[:, None, None, :] ** self.dE[None], dim=-1)  # (B, D, n)
        J = dmono * T[..., None]
        onehot = torch.nn.functional.one_hot(self.tcoord, self.n).to(x.dtype) * (self.kind > 0)[:, None]
        return J + (mono * dT)[..., None] * onehot[None]

    # numpy fast path (same formulas; used by the filter's per-step path, checked against torch in tests).
    # Per call: a small table of the distinct factors (1, 0, x_l, the powers x_l^p and p x_l^(p-1) that
    # occur, cos / sin / -sin of the trig coordinates), one row per factor and one column per state; then
    # every value and derivative entry is the product of S table rows, gathered with one `np.take` of
    # precomputed indices (`_StackPlan`). No Python loops over features or states.
    def _load_from_state_dict(self, *args, **kwargs):
        self.__dict__.pop("_np_plan", None)  # buffers change: rebuild the numpy plan
        super()._load_from_state_dict(*args, **kwargs)

    def _plan(self) -> _StackPlan:
        plan = self.__dict__.get("_np_plan")
        if plan is None:
            plan = _StackPlan(self.E.numpy().astype(np.int64), self.kind.numpy(), self.tcoord.numpy())
            self.__dict__["_np_plan"] = plan
        return plan

    def stack_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (D, 1 + n, B): column 0 is phi(x), column 1 + j is d phi / dx_j.

        Feature-major with the states last: `KoopmanModel.predict_np` multiplies it by C_x A^k without
        copying it first (the result is a view into a slightly larger array)."""
        return self._plan().stack(x)

    def stack_one_np(self, x: np.ndarray) -> np.ndarray | None:
        """One state (1, n) float64 -> [phi | d phi/dx] (D, 1 + n) by the compiled kernel in as few Python
        steps as it takes (the one-state lift of `KoopmanModel.predict_one_np` and `Controller.predict`);
        None when the kernels are off or cannot compile (then `stack_np` answers)."""
        return self._plan().stack_one(x)

    def jacobian_sparsity(self) -> tuple[tuple[np.ndarray | None, ...], np.ndarray]:
        """Where d phi / dx may be nonzero, from the exponents and trig factors alone.

        Returns:
            (rows, constant), read-only and the same objects until the buffers change (`load_state_dict`):
            rows[j] (j = 0..n-1) the features i with d phi_i / dx_j not identically zero, ascending, or None
            when column j is the same for every x (x_j enters only as the feature x_j itself); constant
            (D, n) those constant columns (zeros in the others).
        """
        p = self._plan()
        return p.sparse_rows, p.sparse_constant

    def sparse_stack_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (W, B): phi(x) (rows 0..D-1), then d phi_i / dx_j at the rows i of
        `jacobian_sparsity` of each column j that varies, j ascending (W = D + their count). The products
        of `stack_np`'s numpy plan, only where the Jacobian can be nonzero: `KoopmanModel.predict_np`'s
        batched path (Dubins: 49 of 105 entries)."""
        return self._plan().sparse_stack(x)

    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """(B, n) float64 numpy -> phi (B, D) and, if asked, d phi/dx (B, D, n) (C-contiguous)."""
        p = self._plan()
        if not jacobian:
            if x.shape[0] <= JIT_MAX_BATCH and _jit.enabled():  # the values `stack_np` gives, to the bit
                return np.ascontiguousarray(p.stack(x)[:, 0].T), None
            return np.ascontiguousarray(p.values(x).T), None
        s = p.stack(x)
        return np.ascontiguousarray(s[:, 0].T), np.ascontiguousarray(s[:, 1:].transpose(2, 0, 1))

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (B, D)."""
        return self.features_and_jacobian_np(x, jacobian=False)[0]

    def jacobian_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (B, D, n)."""
        return self.features_and_jacobian_np(x)[1]

    def entry_bounds(self, lo: ArrayLike, hi: ArrayLike) -> torch.Tensor:
        """Interval bounds on every Jacobian entry over a box.

        Args:
            lo: (n,) lower corner of the box.
            hi: (n,) upper corner.

        Returns:
            M (D, n) with |d phi_i / d x_j| <= M_ij on [lo, hi].

        Raises:
            ValueError: not a box lo <= hi of length n.
        """
        lo = torch.as_tensor(lo, dtype=torch.float64)
        hi = torch.as_tensor(hi, dtype=torch.float64)
        if lo.shape != (self.n,) or hi.shape != (self.n,) or bool((hi < lo).any()):
            raise ValueError(f"lipschitz_bound: expected a box lo <= hi of length {self.n}")
        amax = torch.maximum(lo.abs(), hi.abs())
        mono_max = torch.prod(amax[None] ** self.E, dim=-1)  # (D,)
        dmono_max = self.E * torch.prod(amax[None, None] ** self.dE, dim=-1)  # (D, n)
        onehot = torch.nn.functional.one_hot(self.tcoord, self.n).to(torch.float64) * (self.kind > 0)[:, None]
        return dmono_max + mono_max[:, None] * onehot

    def lipschitz_bound(self, lo: ArrayLike, hi: ArrayLike) -> float:
        """||M||_2 of `entry_bounds` (an upper bound on every Jacobian's spectral norm on the box)."""
        return float(torch.linalg.matrix_norm(self.entry_bounds(lo, hi), ord=2))

    def spec(self) -> dict:
        inv = {v: k for k, v in _TRIG.items()}
        return {
            "type": "polytrig",
            "exponents": self.E.to(torch.int64).tolist(),
            "trig": [inv[int(k)] for k in self.kind],
            "trig_coord": self.tcoord.tolist(),
            "names": self.names,
        }

    @classmethod
    def from_spec(cls, spec: dict) -> PolyTrigDictionary:
        return cls(spec["exponents"], spec["trig"], spec["trig_coord"], spec.get("names"))


class _StackPlan:
    """Gather plan of `PolyTrigDictionary.stack_np` for exponents E (D, n), trig kinds and coordinates (D,).

    Table rows (one column per state): ONE, ZERO, x_l (n rows), x_l^p and p x_l^(p-1) for every power
    p >= 2 that occurs, then cos, sin and -sin of each coordinate used inside a trig factor. Each entry is
    the product of `S` rows, factors in the order of the torch formulas (coordinates ascending, then the
    trig factor); factors x_l^0 (exactly 1, even for inf / NaN) are left out, lists padded with ONE:

        value  phi_i         = prod_l x_l^E_il * T_i
        part1  d/dx_j        = prod_{l != j} x_l^E_il * E_ij x_j^(E_ij - 1) * T_i
        part2  (mono dT)_i   = prod_l x_l^E_il * dT_i, added to column tcoord_i when kind_i > 0.
    """

    ONE, ZERO, X0 = 0, 1, 2

    def __init__(self, E: np.ndarray, kind: np.ndarray, tcoord: np.ndarray):
        D, n = E.shape
        self.n = n
        self.E, self.kind, self.tcoord = E.astype(np.int64), kind.astype(np.int64), tcoord.astype(np.int64)
        self.emax = int(E.max(initial=0))
        pows = [(l, p) for l in range(n) for p in range(2, int(E[:, l].max(initial=0)) + 1)]
        tco = sorted({int(tcoord[i]) for i in range(D) if kind[i] > 0})
        self.p0 = self.X0 + n  # powers, then their derivatives, then cos, sin, -sin
        self.d0 = self.p0 + len(pows)
        self.c0 = self.d0 + len(pows)
        self.s0 = self.c0 + len(tco)
        self.m0 = self.s0 + len(tco)
        self.rows = self.m0 + len(tco)
        row = {lp: self.p0 + k for k, lp in enumerate(pows)}
        tpos = {a: k for k, a in enumerate(tco)}

        def power(l, p):
            return self.ONE if p == 0 else self.X0 + l if p == 1 else row[(l, p)]

        def dpower(l, p):
            return self.ZERO if p == 0 else self.ONE if p == 1 else row[(l, p)] + len(pows)

        def trig(i, derivative):
            if kind[i] == 0:
                return self.ZERO if derivative else self.ONE
            k = tpos[int(tcoord[i])]
            if kind[i] == 1:  # cos: d = -sin
                return self.m0 + k if derivative else self.c0 + k
            return self.c0 + k if derivative else self.s0 + k  # sin: d = cos

        self.pow_coord = np.array([l for l, _ in pows], dtype=np.int64)
        self.pow_exp = np.array([p for _, p in pows], dtype=np.float64)[:, None]  # (powers, 1)
        self.dpow_src = np.array([power(l, p - 1) for l, p in pows], dtype=np.int64)
        self.trig_coord = np.array(tco, dtype=np.int64)
        entries = []  # (D, n + 2) lists of rows: value, part1 for j = 0..n-1, part2
        for i in range(D):
            mono = [power(l, E[i, l]) for l in range(n) if E[i, l] > 0]
            part1 = [
                [
                    dpower(l, E[i, l]) if l == j else power(l, E[i, l])
                    for l in range(n)
                    if E[i, l] > 0 or l == j
                ]
                + [trig(i, False)]
                for j in range(n)
            ]
            entries.append([mono + [trig(i, False)], *part1, mono + [trig(i, True)]])
        self.idx = _padded(entries)  # (S, D, n + 2)
        self.idx_value = _padded([[e[0]] for e in entries])[:, :, 0].copy()  # (S0, D)
        onehot = np.zeros((D, n, 1))
        hit = np.flatnonzero(kind > 0)
        onehot[hit, tcoord[hit], 0] = 1.0
        self.onehot = onehot
        self._consts = np.array([[1.0], [0.0]])  # rows ONE, ZERO
        # one state (the filter's per-step call): the table in Python floats, one gather, (D, n + 2) products
        self._pows = [(int(l), float(p)) for l, p in pows]
        self._dpow = [(int(src), float(p)) for src, (_, p) in zip(self.dpow_src, pows, strict=True)]
        self._tco = [int(a) for a in tco]
        self.onehot_one = onehot[:, :, 0]  # (D, n)
        self._sparse(E, kind, tcoord)

    def _sparse(self, E: np.ndarray, kind: np.ndarray, tcoord: np.ndarray) -> None:
        """The plan of `sparse_stack`: per coordinate j the rows where d phi / dx_j may be nonzero (None for
        a constant column), and gathers of the value column and those part1 / part2 entries of `idx`."""
        D, n = E.shape
        sparse_rows, self.sparse_constant = [], np.zeros((D, n))
        picks = [self.idx[:, :, 0]]  # (S, D) values
        part2, at = [], D
        for j in range(n):
            rows = [i for i in range(D) if E[i, j] > 0 or (kind[i] > 0 and tcoord[i] == j)]
            unit = [i for i in rows if kind[i] == 0 and E[i, j] == 1 and E[i].sum() == 1]
            if len(unit) == len(rows):  # x_j enters only as itself: d phi / dx_j = sum of unit vectors
                sparse_rows.append(None)
                self.sparse_constant[rows, j] = 1.0
                continue
            sparse_rows.append(np.array(rows, dtype=np.int64))
            picks.append(self.idx[:, rows, 1 + j])
            part2 += [(at + k, i) for k, i in enumerate(rows) if kind[i] > 0 and tcoord[i] == j]
            at += len(rows)
        self.sparse_rows = tuple(sparse_rows)
        for a in (self.sparse_constant, *(r for r in self.sparse_rows if r is not None)):
            a.flags.writeable = False
        self.sparse_idx = np.concatenate(picks, axis=1)  # (S, W)
        self.sparse_pos2 = np.array([w for w, _ in part2], dtype=np.int64)
        self.sparse_idx2 = self.idx[:, [i for _, i in part2], n + 1] if part2 else None  # (S, W2)

    def sparse_stack(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (W, B) (see `PolyTrigDictionary.sparse_stack_np`)."""
        tab = self.table(x, multiply=True)
        P = _product(tab.take(self.sparse_idx, 0))
        if self.sparse_idx2 is not None:
            P[self.sparse_pos2] += _product(tab.take(self.sparse_idx2, 0))
        return P

    def table(self, x: np.ndarray, multiply: bool = False) -> np.ndarray:
        """(B, n) -> (rows, B) factor table; the powers by np.power, or with `multiply` by repeated
        multiplication x^p = x^(p-1) x (as the compiled kernel: faster, may differ in the last place)."""
        xT = x.T
        tab = np.empty((self.rows, x.shape[0]))
        tab[: self.X0] = self._consts
        tab[self.X0 : self.p0] = xT
        if self.pow_coord.size:
            if multiply:  # x^p = x^(p-1) x: the powers of each coordinate ascend in p, so the source is ready
                for k, (src, l) in enumerate(zip(self.dpow_src, self.pow_coord, strict=True)):
                    np.multiply(tab[src], tab[self.X0 + l], out=tab[self.p0 + k])
            else:
                np.power(xT.take(self.pow_coord, 0), self.pow_exp, out=tab[self.p0 : self.d0])
            np.multiply(tab.take(self.dpow_src, 0), self.pow_exp, out=tab[self.d0 : self.c0])  # p x^(p-1)
        if self.trig_coord.size:
            a = xT.take(self.trig_coord, 0)
            np.cos(a, out=tab[self.c0 : self.s0])
            np.sin(a, out=tab[self.s0 : self.m0])
            np.negative(tab[self.s0 : self.m0], out=tab[self.m0 :])
        return tab

    def table_one(self, x: list[float]) -> np.ndarray:
        """One state x (n Python floats) -> the (rows,) factor table of `table`, computed with Python floats:
        the same operations (x ** p and p x ** (p - 1) through the C library's pow, cos and sin), without a
        numpy call per row group. Raises OverflowError / ValueError where numpy would give inf or NaN (a
        huge power, cos of inf): the caller then takes `table`."""
        t = [1.0, 0.0, *x]
        for l, p in self._pows:
            t.append(x[l] ** p)
        for src, p in self._dpow:
            t.append(t[src] * p)
        if self._tco:
            a = [x[c] for c in self._tco]
            sin = list(map(math.sin, a))
            t += map(math.cos, a)
            t += sin
            t += [-v for v in sin]
        return np.array(t)

    def stack(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (D, 1 + n, B): values and Jacobian columns (see `PolyTrigDictionary.stack_np`).

        Batches of up to JIT_MAX_BATCH states take the compiled kernel `_stack_kernel` when it is enabled
        (`kcbf._jit`): one call instead of a dozen numpy calls (one Dubins state: 2.3-3.3 against 13-15 us,
        docs/benchmarks.md); larger batches the vectorised numpy plan, which is faster per state there."""
        n = self.n
        if x.shape[0] <= JIT_MAX_BATCH and _jit.enabled():
            out = self.stack_compiled(x)
            if out is not None:
                return out
        if x.shape[0] == 1:  # one state: ~3x fewer numpy calls
            try:
                t = self.table_one(x[0].tolist())
            except (OverflowError, ValueError):  # Python raises where numpy gives inf / NaN: numpy's table
                t = None
            if t is not None:
                P = _product(t.take(self.idx))  # (D, n + 2)
                P[:, 1 : n + 1] += P[:, n + 1 :] * self.onehot_one
                return P[:, : n + 1, None]
        P = _product(self.table(x).take(self.idx, 0))  # (D, n + 2, B)
        P[:, 1 : n + 1] += P[:, n + 1 :] * self.onehot
        return P[:, : n + 1]

    def values(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> phi (D, B)."""
        return _product(self.table(x).take(self.idx_value, 0))

    def stack_one(self, x: np.ndarray) -> np.ndarray | None:
        """`PolyTrigDictionary.stack_one_np`: (1, n) -> (D, 1 + n) (a view of a new array), or None."""
        if not _jit.ENABLED:
            return None
        args = self.__dict__.get("_kernel_args")
        if args is None:
            return self._first_one(x)
        out = np.empty((args[0].shape[0], self.n + 1, 1))
        _stack_kernel(np.ascontiguousarray(x), *args, out)
        return out[:, :, 0]

    def _first_one(self, x: np.ndarray) -> np.ndarray | None:
        """`stack_one`'s first call: through `stack_compiled`, which compiles and says why it cannot."""
        out = self.stack_compiled(x)
        return None if out is None else out[:, :, 0]

    def stack_compiled(self, x: np.ndarray) -> np.ndarray | None:
        """`stack` by the compiled kernel (D, 1 + n, B), or None when it cannot compile (then the kernels are
        disabled for the process, `kcbf._jit.disable`, and the numpy plan answers)."""
        args = self.__dict__.get("_kernel_args")
        if args is None:
            args = self._kernel_args = (np.ascontiguousarray(self.E), self.kind, self.tcoord, self.emax)
        out = np.empty((args[0].shape[0], self.n + 1, x.shape[0]))
        try:
            _stack_kernel(np.ascontiguousarray(x), *args, out)
        except Exception as exc:  # noqa: BLE001 - a numba compile error: fall back, never fail the step
            if not isinstance(exc, _jit.numba.core.errors.NumbaError):  # pragma: no cover
                raise
            _jit.disable(f"PolyTrigDictionary kernel: {exc}")
            return None
        return out


JIT_MAX_BATCH = 64  # `_StackPlan.stack`: the compiled kernel up to this many states, the numpy plan above


@_jit.njit
def _stack_kernel(x, E, kind, tcoord, emax, out):  # pragma: no cover - compiled (tests call it compiled)
    """Values and Jacobian columns of products of monomials and one trig factor, state by state.

    x (B, n) float64; E (D, n) int64 exponents; kind (D,) 0 none / 1 cos / 2 sin; tcoord (D,) the trig
    coordinate; emax the largest exponent; out (D, 1 + n, B): out[i, 0, b] = phi_i(x_b), out[i, 1 + j, b] =
    d phi_i / d x_j. The formulas of `_StackPlan` (factors x_l^0 left out, coordinates ascending, the trig
    factor last); the powers by repeated multiplication, which may differ from pow() in the last place."""
    B, n = x.shape
    D = E.shape[0]
    pw = np.empty((n, emax + 1))
    for b in range(B):
        for l in range(n):
            pw[l, 0] = 1.0
            for p in range(1, emax + 1):
                pw[l, p] = pw[l, p - 1] * x[b, l]
        for i in range(D):
            k = kind[i]
            T, dT = 1.0, 0.0
            if k == 1:
                T, dT = math.cos(x[b, tcoord[i]]), -math.sin(x[b, tcoord[i]])
            elif k == 2:
                T, dT = math.sin(x[b, tcoord[i]]), math.cos(x[b, tcoord[i]])
            mono = 1.0
            for l in range(n):
                if E[i, l] > 0:
                    mono *= pw[l, E[i, l]]
            out[i, 0, b] = mono * T
            for j in range(n):
                d = 0.0
                if E[i, j] > 0:
                    d = 1.0
                    for l in range(n):
                        el = E[i, l]
                        if l == j:
                            d *= el * pw[l, el - 1]
                        elif el > 0:
                            d *= pw[l, el]
                    d *= T
                if k > 0 and tcoord[i] == j:
                    d += mono * dT
                out[i, 1 + j, b] = d


def _product(g: np.ndarray) -> np.ndarray:
    """Product over the first axis (length >= 2), left to right: (S, ...) -> (...)."""
    out = np.multiply(g[0], g[1])
    for s in range(2, g.shape[0]):
        out *= g[s]
    return out


def _padded(entries: list) -> np.ndarray:
    """Nested lists [D][c] of row lists -> (S, D, c) int64, S >= 2, each list padded with `_StackPlan.ONE`."""
    S = max(2, *(len(r) for e in entries for r in e))  # `_product` takes two factors or more
    out = np.full((S, len(entries), len(entries[0])), _StackPlan.ONE, dtype=np.int64)
    for i, e in enumerate(entries):
        for c, r in enumerate(e):
            out[: len(r), i, c] = r
    return out


def dubins_dictionary() -> PolyTrigDictionary:
    """The paper's 21 functions for x = [X, Y, v, theta], in the authors' order:
    [1, X, Y, v, theta, v^2..v^5, cos, sin, v cos, v sin, v^2 cos, v^2 sin, ..., v^5 cos, v^5 sin]."""
    rows, trig, names = [], [], []

    def add(e, t, name):
        rows.append(e)
        trig.append(t)
        names.append(name)

    add([0, 0, 0, 0], "none", "1")
    for j, nm in enumerate(("X", "Y", "v", "theta")):
        e = [0, 0, 0, 0]
        e[j] = 1
        add(e, "none", nm)
    for p in range(2, 6):
        add([0, 0, p, 0], "none", f"v^{p}")
    add([0, 0, 0, 0], "cos", "cos(theta)")
    add([0, 0, 0, 0], "sin", "sin(theta)")
    for p in range(1, 6):
        add([0, 0, p, 0], "cos", f"v^{p} cos(theta)")
        add([0, 0, p, 0], "sin", f"v^{p} sin(theta)")
    return PolyTrigDictionary(rows, trig, [3] * len(rows), names)


def monomial_dictionary(
    n: int,
    degree: int = 3,
    angle_coords: Sequence[int] = (),
    poly_coords: Sequence[int] | None = None,
    trig_degree: int | None = None,
) -> PolyTrigDictionary:
    """Generic dictionary: [1, x, monomials of degree 2..degree in `poly_coords`, cos/sin of each angle
    coordinate, and cos/sin times monomials of degree 1..trig_degree in `poly_coords`].

    Args:
        n: state dimension.
        degree: highest total degree of the monomials (>= 1).
        angle_coords: the coordinates lifted as cos/sin.
        poly_coords: the coordinates in the monomials (None: every coordinate that is not an angle).
        trig_degree: highest degree of the monomials multiplying cos/sin (None: degree - 1).

    Returns:
        The dictionary.

    Raises:
        ValueError: n or degree < 1, angle coordinates out of range.
    """
    if n < 1:
        raise ValueError(f"dictionary: state dimension must be >= 1, got {n}")
    if degree < 1:
        raise ValueError(f"dictionary.degree: must be >= 1, got {degree}")
    angle_coords = tuple(int(a) for a in angle_coords)
    if any(a < 0 or a >= n for a in angle_coords):
        raise ValueError(f"dictionary.angle_coords: indices must be in [0, {n})")
    if poly_coords is None:
        poly_coords = tuple(j for j in range(n) if j not in angle_coords)
    poly_coords = tuple(int(j) for j in poly_coords)
    trig_degree = degree - 1 if trig_degree is None else int(trig_degree)
    rows, trig, tc = [[0] * n], ["none"], [0]
    for j in range(n):
        e = [0] * n
        e[j] = 1
        rows.append(e)
        trig.append("none")
        tc.append(0)

    def monos(lo_deg, hi_deg):
        for d in range(lo_deg, hi_deg + 1):
            for combo in itertools.combinations_with_replacement(poly_coords, d):
                e = [0] * n
                for j in combo:
                    e[j] += 1
                yield e

    for e in monos(2, degree):
        rows.append(e)
        trig.append("none")
        tc.append(0)
    for a in angle_coords:
        for t in ("cos", "sin"):
            rows.append([0] * n)
            trig.append(t)
            tc.append(a)
        for e in monos(1, trig_degree):
            for t in ("cos", "sin"):
                rows.append(list(e))
                trig.append(t)
                tc.append(a)
    return PolyTrigDictionary(rows, trig, tc)
