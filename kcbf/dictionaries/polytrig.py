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

import numpy as np
import torch

from kcbf.dictionaries.base import Dictionary

_TRIG = {"none": 0, "cos": 1, "sin": 2}


class PolyTrigDictionary(Dictionary):
    """Args:
        exponents: (D, n) non-negative integer exponents.
        trig: length-D list of "none" | "cos" | "sin".
        trig_coord: length-D list of the coordinate inside the trig factor (ignored for "none").
        names: optional feature names.
    """

    def __init__(self, exponents, trig, trig_coord, names=None):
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
                raise ValueError(f"dictionary: the state coordinate x{j} itself must be a feature (C_x exact)")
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
    # Per call: a table of x_j^p and p x_j^(p-1) (cumulative products) and of [1, cos, sin] / [0, -sin, cos]
    # per coordinate, then every factor of every feature and of its derivatives is one `np.take` with
    # precomputed flat indices; no float powers, no Python loops over features.
    def _load_from_state_dict(self, *args, **kwargs):
        self.__dict__.pop("_np_plan", None)  # buffers change: rebuild the numpy plan
        super()._load_from_state_dict(*args, **kwargs)

    def _plan(self) -> dict:
        plan = self.__dict__.get("_np_plan")
        if plan is None:
            E = self.E.numpy().astype(np.int64)
            kind, tc = self.kind.numpy(), self.tcoord.numpy()
            n, D = self.n, self.D
            w = int(E.max(initial=0)) + 1  # powers 0..pmax
            l_idx = np.arange(n)
            base = l_idx[None, :] * 2 * w + E  # (D, n): offset of x_l^{E_il} in the flat table
            deriv = np.eye(n, dtype=bool)[None]  # (1, n(j), n(l))
            idx_j = np.where(deriv, base[:, None, :] + w, base[:, None, :])  # (D, n, n)
            onehot = np.zeros((D, n))
            rows = np.flatnonzero(kind > 0)
            onehot[rows, tc[rows]] = 1.0
            plan = {"w": w, "idx0": base, "idxJ": idx_j, "tidx": tc * 3 + kind, "onehot": onehot,
                    "p": np.arange(1, w, dtype=np.float64), "pw": np.arange(w, dtype=np.float64)}
            self.__dict__["_np_plan"] = plan
        return plan

    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """(B, n) float64 numpy -> phi (B, D) and, if asked, d phi/dx (B, D, n)."""
        p = self._plan()
        B, n, w = x.shape[0], self.n, p["w"]
        tab = np.empty((B, n, 2, w))
        np.power(x[:, :, None], p["pw"], out=tab[:, :, 0, :])  # x^0 .. x^pmax (integer-valued exponents)
        tab[:, :, 1, 0] = 0.0
        np.multiply(tab[:, :, 0, :-1], p["p"], out=tab[:, :, 1, 1:])  # d/dx x^p = p x^(p-1)
        flat = tab.reshape(B, -1)
        mono = _prod_last(np.take(flat, p["idx0"], axis=1))  # (B, D)
        trig = np.empty((B, n, 2, 3))  # [1, cos, sin] and their derivatives [0, -sin, cos]
        trig[:, :, 0, 0], trig[:, :, 1, 0] = 1.0, 0.0
        np.cos(x, out=trig[:, :, 0, 1])
        np.sin(x, out=trig[:, :, 0, 2])
        np.negative(trig[:, :, 0, 2], out=trig[:, :, 1, 1])
        trig[:, :, 1, 2] = trig[:, :, 0, 1]
        tflat = trig.reshape(B, n, 6)
        T = np.take(tflat[:, :, :3].reshape(B, -1), p["tidx"], axis=1)
        z = mono * T
        if not jacobian:
            return z, None
        dT = np.take(tflat[:, :, 3:].reshape(B, -1), p["tidx"], axis=1)
        J = _prod_last(np.take(flat, p["idxJ"], axis=1))  # (B, D, n): d mono / dx_j
        J *= T[..., None]
        J += (mono * dT)[..., None] * p["onehot"]
        return z, J

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (B, D)."""
        return self.features_and_jacobian_np(x, jacobian=False)[0]

    def jacobian_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) float64 numpy -> (B, D, n)."""
        return self.features_and_jacobian_np(x)[1]

    def entry_bounds(self, lo, hi) -> torch.Tensor:
        """M (D, n) with |d phi_i/d x_j| <= M_ij on the box [lo, hi]."""
        lo = torch.as_tensor(lo, dtype=torch.float64)
        hi = torch.as_tensor(hi, dtype=torch.float64)
        if lo.shape != (self.n,) or hi.shape != (self.n,) or bool((hi < lo).any()):
            raise ValueError(f"lipschitz_bound: expected a box lo <= hi of length {self.n}")
        amax = torch.maximum(lo.abs(), hi.abs())
        mono_max = torch.prod(amax[None] ** self.E, dim=-1)  # (D,)
        dmono_max = self.E * torch.prod(amax[None, None] ** self.dE, dim=-1)  # (D, n)
        onehot = torch.nn.functional.one_hot(self.tcoord, self.n).to(torch.float64) * (self.kind > 0)[:, None]
        return dmono_max + mono_max[:, None] * onehot

    def lipschitz_bound(self, lo, hi) -> float:
        return float(torch.linalg.matrix_norm(self.entry_bounds(lo, hi), ord=2))

    def spec(self) -> dict:
        inv = {v: k for k, v in _TRIG.items()}
        return {"type": "polytrig", "exponents": self.E.to(torch.int64).tolist(),
                "trig": [inv[int(k)] for k in self.kind], "trig_coord": self.tcoord.tolist(), "names": self.names}

    @classmethod
    def from_spec(cls, spec: dict) -> PolyTrigDictionary:
        return cls(spec["exponents"], spec["trig"], spec["trig_coord"], spec.get("names"))


def _prod_last(a: np.ndarray) -> np.ndarray:
    """Product over a short last axis: numpy's reduction for small arrays, explicit multiplies for large ones
    (the reduction over a length-4 axis is slow per element, the loop costs per call)."""
    if a.size < 4096:
        return a.prod(axis=-1)
    out = a[..., 0].copy()
    for j in range(1, a.shape[-1]):
        out *= a[..., j]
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


def monomial_dictionary(n: int, degree: int = 3, angle_coords=(), poly_coords=None,
                        trig_degree: int | None = None) -> PolyTrigDictionary:
    """Generic dictionary: [1, x, monomials of degree 2..degree in `poly_coords`, cos/sin of each angle
    coordinate, and cos/sin times monomials of degree 1..trig_degree in `poly_coords`]."""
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
