"""The paper's hand-crafted quadrotor dictionaries (SPEC §3): 47 functions, 51 with the ground-effect terms.

Order (0-based feature index; x = [p, (phi, theta, psi), v, omega, Omega], W_i = Omega_i^2, b3 = R e3):

     0        1
     1..16    x
    17..22    omega3 c_phi t_theta, omega2 s_phi t_theta, omega2 c_phi, omega3 s_phi, omega3 c_phi / c_theta,
              omega2 s_phi / c_theta                                       (the terms of T(eta) omega)
    23..34    b3 W1 (3), b3 W2 (3), b3 W3 (3), b3 W4 (3)                   (thrust of each rotor, world frame)
    35..38    W1..W4
    39..41    omega2 omega3, omega1 omega3, omega1 omega2                  (gyroscopic terms)
    42..45    v1 c_psi, v2 s_psi, v2 c_psi, v1 s_psi                       (yaw-frame velocity of the backup)
    46        1 / (c_phi c_theta)                                          (the backup's feed-forward)
    47..50    W_i / (1 - (r / (4 z))^2), i = 1..4 (variant 51 only; r = rotor_radius = 0.1 m)

Representation. Every feature is a sum of terms coef * prod_k u_k(x_{j_k}) of elementary one-coordinate
factors u in {x, x^2, sin, cos, tan, sec, ge} (ge(z) = 1 / (1 - (r/(4z))^2)). The Jacobian is the product rule
applied to that table once at construction (derivative factors: 1, 2x, cos, -sin, sec^2, sec tan, ge'), so
`jacobian` is exact, analytic and needs no autograd. Evaluation is table driven: one gather of all factor
values and a product per term, then a (terms x outputs) matrix product; the numpy fast path
(`features_and_jacobian_np`, used by `KoopmanModel.predict_np` in the filter) runs the same plan.

Certified Lipschitz bound on a box [lo, hi] (`lipschitz_bound`): each factor's supremum of |u| over the box
coordinate's interval is computed exactly (|sin|, |cos| from the interval's position relative to the extrema;
|tan|, |sec| from the endpoints when the interval holds no pole; ge, |ge'| decrease in z > r/4), so
|dphi_i/dx_j| <= M_ij = sum over its terms |coef| prod sup|u|. Since ||J||_2 <= || |J| ||_2 <= ||M||_2 for
entrywise bounds and the box is convex, L = ||M||_2 is a Lipschitz constant of phi on the box (Euclidean
norm). It is +inf when the box reaches a pole (|phi| or |theta| = pi/2, or z <= r/4).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kcbf.dictionaries.base import Dictionary

N_STATES = 16
VARIANTS = (47, 51)
# elementary factor kinds
_ONE, _X, _SQ, _SIN, _COS, _TAN, _SEC, _GE, _DGE = range(9)
_PHI, _THETA, _PSI, _Z = 3, 4, 5, 2
_V1, _V2 = 6, 7
_W1, _W2, _W3 = 9, 10, 11
_OM = (12, 13, 14, 15)


def _feature_terms(variant: int) -> tuple[list[list[tuple[float, list[tuple[int, int]]]]], list[str]]:
    """Features as lists of terms (coef, [(kind, coordinate), ...]) and their names, in the paper's order."""
    feats, names = [], []

    def add(name, *terms):
        feats.append([(float(c), list(f)) for c, f in terms])
        names.append(name)

    sph, cph, tth, secth = (_SIN, _PHI), (_COS, _PHI), (_TAN, _THETA), (_SEC, _THETA)
    sth, cth, sps, cps = (_SIN, _THETA), (_COS, _THETA), (_SIN, _PSI), (_COS, _PSI)
    w1, w2, w3 = (_X, _W1), (_X, _W2), (_X, _W3)
    add("1", (1, []))
    state_names = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "omega1", "omega2", "omega3",
                   "Omega1", "Omega2", "Omega3", "Omega4")
    for j, nm in enumerate(state_names):
        add(nm, (1, [(_X, j)]))
    add("omega3 c_phi t_theta", (1, [w3, cph, tth]))
    add("omega2 s_phi t_theta", (1, [w2, sph, tth]))
    add("omega2 c_phi", (1, [w2, cph]))
    add("omega3 s_phi", (1, [w3, sph]))
    add("omega3 c_phi / c_theta", (1, [w3, cph, secth]))
    add("omega2 s_phi / c_theta", (1, [w2, sph, secth]))
    for i, om in enumerate(_OM, start=1):
        Wi = (_SQ, om)
        # b3 = (c_psi s_theta c_phi + s_psi s_phi, s_psi s_theta c_phi - c_psi s_phi, c_theta c_phi)
        add(f"b3x W{i}", (1, [cps, sth, cph, Wi]), (1, [sps, sph, Wi]))
        add(f"b3y W{i}", (1, [sps, sth, cph, Wi]), (-1, [cps, sph, Wi]))
        add(f"b3z W{i}", (1, [cth, cph, Wi]))
    for i, om in enumerate(_OM, start=1):
        add(f"W{i}", (1, [(_SQ, om)]))
    add("omega2 omega3", (1, [w2, w3]))
    add("omega1 omega3", (1, [w1, w3]))
    add("omega1 omega2", (1, [w1, w2]))
    add("v1 c_psi", (1, [(_X, _V1), cps]))
    add("v2 s_psi", (1, [(_X, _V2), sps]))
    add("v2 c_psi", (1, [(_X, _V2), cps]))
    add("v1 s_psi", (1, [(_X, _V1), sps]))
    add("1 / (c_phi c_theta)", (1, [(_SEC, _PHI), secth]))
    if variant == 51:
        for i, om in enumerate(_OM, start=1):
            add(f"W{i} / (1 - (r/(4z))^2)", (1, [(_SQ, om), (_GE, _Z)]))
    return feats, names


def _derivative(kind: int) -> tuple[float, list[int]]:
    """d u / d x_j of an elementary factor as (coef, [factor kinds on the same coordinate])."""
    return {_X: (1.0, []), _SQ: (2.0, [_X]), _SIN: (1.0, [_COS]), _COS: (-1.0, [_SIN]),
            _TAN: (1.0, [_SEC, _SEC]), _SEC: (1.0, [_SEC, _TAN]), _GE: (1.0, [_DGE])}[kind]


class QuadrotorDictionary(Dictionary):
    """The authors' quadrotor lift (module docstring).

    Args:
        variant: 47 (the paper's functions) or 51 (with the ground-effect terms).
        rotor_radius: r (m) of the ground-effect terms.

    Raises:
        ValueError: another variant, a radius that is not positive and finite.
    """

    TYPE = "quadrotor"
    constant_index = 0

    def __init__(self, variant: int = 47, rotor_radius: float = 0.1):
        super().__init__()
        if isinstance(variant, bool) or variant not in VARIANTS:
            raise ValueError(f"dictionary.variant: quadrotor dictionaries have 47 or 51 functions, "
                             f"got {variant!r}")
        if isinstance(rotor_radius, bool) or not isinstance(rotor_radius, (int, float)) or not (
                math.isfinite(rotor_radius) and rotor_radius > 0):
            raise ValueError(f"dictionary.rotor_radius: must be a positive finite number, "
                             f"got {rotor_radius!r}")
        self.variant = int(variant)
        self.rotor_radius = float(rotor_radius)
        self.n = N_STATES
        feats, self.names = _feature_terms(self.variant)
        self.D = len(feats)
        # factor table: every (kind, coordinate) pair used by a feature or a derivative; column 0 is 1
        factors: list[tuple[int, int]] = [(_ONE, 0)]
        index: dict[tuple[int, int], int] = {(_ONE, 0): 0}

        def fid(kind: int, coord: int) -> int:
            if (kind, coord) not in index:
                index[(kind, coord)] = len(factors)
                factors.append((kind, coord))
            return index[(kind, coord)]

        terms, jterms = [], []  # (output, coef, [factor ids]); output = feature i, resp. i * n + j
        for i, feat in enumerate(feats):
            for coef, fac in feat:
                terms.append((i, coef, [fid(k, c) for k, c in fac]))
                for pos, (k, c) in enumerate(fac):  # product rule
                    dcoef, dkinds = _derivative(k)
                    rest = [fid(kk, cc) for q, (kk, cc) in enumerate(fac) if q != pos]
                    jterms.append((i * self.n + c, coef * dcoef, rest + [fid(dk, c) for dk in dkinds]))
        # reorder the table by kind, so each kind's values come from one vectorised operation
        order = sorted(range(len(factors)), key=lambda q: factors[q])
        remap = {old: new for new, old in enumerate(order)}
        self._factors = [factors[q] for q in order]
        self._terms = [(o, c, [remap[q] for q in f]) for o, c, f in terms]
        self._jterms = [(o, c, [remap[q] for q in f]) for o, c, f in jterms]
        kinds = sorted({k for k, _ in self._factors})
        self._kind_coords = [(k, [c for kk, c in self._factors if kk == k]) for k in kinds]
        self._np = {}
        for name, tl, n_out in (("feat", self._terms, self.D), ("jac", self._jterms, self.D * self.n)):
            width = max(1, max(len(t[2]) for t in tl))
            # (T, width) factor ids per term, padded with factor 0 (the constant 1)
            idx = np.array([t[2] + [0] * (width - len(t[2])) for t in tl], dtype=np.int64)
            sel = np.zeros((len(tl), n_out))
            for r, (out, coef, _) in enumerate(tl):
                sel[r, out] += coef
            self._np[f"{name}_idx"], self._np[f"{name}_sel"] = idx, sel
            # the numpy path sums the terms into the outputs that have any (most Jacobian entries have none)
            outs = np.flatnonzero(np.abs(sel).sum(0))
            self._np[f"{name}_outs"], self._np[f"{name}_sel_used"] = outs, np.ascontiguousarray(sel[:, outs])
            self.register_buffer(f"_{name}_idx", torch.from_numpy(idx), persistent=False)
            self.register_buffer(f"_{name}_sel", torch.from_numpy(sel), persistent=False)
        self.register_buffer("_state_index", torch.arange(1, 17, dtype=torch.long), persistent=False)
        # numpy factor plan: one gather of every factor's coordinate, then each kind in place on its slice
        self._np["coords"] = np.array([c for _, c in self._factors], dtype=np.int64)
        self._np["slices"], start = [], 0
        for kind, coords in self._kind_coords:
            self._np["slices"].append((kind, slice(start, start + len(coords))))
            start += len(coords)

    @property
    def state_index(self) -> torch.Tensor:
        return self._state_index

    # ---- factor values -------------------------------------------------------------------------------------
    def _factor_values(self, x, xp):
        """(B, n_factors) values of the factor table (ordered by kind); xp is torch or numpy."""
        a2 = (self.rotor_radius / 4) ** 2
        cols = []
        for kind, coords in self._kind_coords:
            if kind == _ONE:
                cols.append(xp.ones_like(x[:, :1]))
                continue
            xc = x[:, coords]
            if kind == _X:
                cols.append(xc)
            elif kind == _SQ:
                cols.append(xc * xc)
            elif kind == _SIN:
                cols.append(xp.sin(xc))
            elif kind == _COS:
                cols.append(xp.cos(xc))
            elif kind == _TAN:
                cols.append(xp.tan(xc))
            elif kind == _SEC:
                cols.append(1.0 / xp.cos(xc))
            elif kind == _GE:
                z2 = xc * xc
                cols.append(z2 / (z2 - a2))
            elif kind == _DGE:
                cols.append(-2 * a2 * xc / (xc * xc - a2) ** 2)
        return xp.concatenate(cols, 1) if xp is np else torch.cat(cols, dim=1)

    def _evaluate(self, x: torch.Tensor, which: str) -> torch.Tensor:
        F = self._factor_values(x, torch)  # (B, n_factors)
        idx = getattr(self, f"_{which}_idx")
        vals = F[:, idx].prod(dim=-1)  # (B, T)
        return vals @ getattr(self, f"_{which}_sel").to(vals)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 16) -> (B, D)."""
        return self._evaluate(x, "feat")

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Exact analytic Jacobian (B, 16) -> (B, D, 16)."""
        return self._evaluate(x, "jac").reshape(x.shape[0], self.D, self.n)

    def _factor_values_np(self, x: np.ndarray) -> np.ndarray:
        """`_factor_values` in numpy, the same operations on one gathered array: (B, 16) -> (B, n_factors)."""
        F = x[:, self._np["coords"]]
        a2 = (self.rotor_radius / 4) ** 2
        for kind, sl in self._np["slices"]:
            f = F[:, sl]
            if kind == _ONE:
                f[...] = 1.0
            elif kind == _SQ:
                np.multiply(f, f, out=f)
            elif kind == _SIN:
                np.sin(f, out=f)
            elif kind == _COS:
                np.cos(f, out=f)
            elif kind == _TAN:
                np.tan(f, out=f)
            elif kind == _SEC:
                np.divide(1.0, np.cos(f), out=f)
            elif kind == _GE:
                z2 = f * f
                np.divide(z2, z2 - a2, out=f)
            elif kind == _DGE:
                f[...] = -2 * a2 * f / (f * f - a2) ** 2
        return F

    def _terms_np(self, F: np.ndarray, which: str) -> np.ndarray:
        """The terms of `which` ("feat" or "jac") summed into their outputs: factor values F (B, n_factors)
        -> (B, D) or (B, D n)."""
        P = self._np
        vals = np.take(F, P[f"{which}_idx"], axis=1).prod(axis=-1)  # (B, T)
        n_out = P[f"{which}_sel"].shape[1]
        outs = P[f"{which}_outs"]
        if outs.size == n_out:
            return vals @ P[f"{which}_sel_used"]
        out = np.zeros((F.shape[0], n_out))
        out[:, outs] = vals @ P[f"{which}_sel_used"]
        return out

    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """numpy fast path: (B, 16) float64 -> phi (B, D) and, if asked, dphi/dx (B, D, 16)."""
        F = self._factor_values_np(x)
        z = self._terms_np(F, "feat")
        if not jacobian:
            return z, None
        return z, self._terms_np(F, "jac").reshape(x.shape[0], self.D, self.n)

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        return self.features_and_jacobian_np(x, jacobian=False)[0]

    def jacobian_np(self, x: np.ndarray) -> np.ndarray:
        return self.features_and_jacobian_np(x)[1]

    # ---- certified Lipschitz constant ----------------------------------------------------------------------
    def _factor_sup(self, kind: int, lo: float, hi: float) -> float:
        """sup |u(t)| over t in [lo, hi] for an elementary factor (exact; inf at a pole)."""
        if kind == _ONE:
            return 1.0
        if kind == _X:
            return max(abs(lo), abs(hi))
        if kind == _SQ:
            return max(lo * lo, hi * hi)
        if kind in (_SIN, _COS):
            # |sin| = 1 at pi/2 + k pi, |cos| = 1 at k pi; otherwise the max of |.| is at an endpoint
            shift = math.pi / 2 if kind == _SIN else 0.0
            k = math.ceil((lo - shift) / math.pi)
            if shift + k * math.pi <= hi:
                return 1.0
            f = math.sin if kind == _SIN else math.cos
            return max(abs(f(lo)), abs(f(hi)))
        if kind in (_TAN, _SEC):
            k = math.ceil((lo - math.pi / 2) / math.pi)  # first pole pi/2 + k pi >= lo
            if math.pi / 2 + k * math.pi <= hi:
                return math.inf
            if kind == _TAN:
                return max(abs(math.tan(lo)), abs(math.tan(hi)))
            return 1.0 / min(abs(math.cos(lo)), abs(math.cos(hi)))
        a = self.rotor_radius / 4
        if lo <= a:  # ge and ge' are evaluated only above the pole z = r/4 (decreasing in magnitude there)
            return math.inf
        if kind == _GE:
            return lo * lo / (lo * lo - a * a)
        if kind == _DGE:
            return 2 * a * a * lo / (lo * lo - a * a) ** 2
        raise AssertionError(kind)

    def entry_bounds(self, lo, hi) -> torch.Tensor:
        """M (D, 16) with |dphi_i/dx_j| <= M_ij on the box [lo, hi]."""
        lo = np.asarray(lo, dtype=np.float64).ravel()
        hi = np.asarray(hi, dtype=np.float64).ravel()
        if lo.shape != (self.n,) or hi.shape != (self.n,) or (hi < lo).any() or not (
                np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"lipschitz_bound: expected a finite box lo <= hi of length {self.n}")
        sup = np.array([self._factor_sup(k, float(lo[c]), float(hi[c])) for k, c in self._factors])
        M = np.zeros(self.D * self.n)
        with np.errstate(invalid="ignore"):
            for out, coef, fids in self._jterms:
                M[out] += abs(coef) * float(np.prod(sup[fids]))  # 0 * inf (a pole) gives NaN: reported inf
        return torch.from_numpy(M.reshape(self.D, self.n))

    def feature_sup(self, lo, hi) -> np.ndarray:
        """(D,) with |phi_i(x)| <= sup_i on the box [lo, hi] (sum of |coef| times the factors' suprema)."""
        lo = np.asarray(lo, dtype=np.float64).ravel()
        hi = np.asarray(hi, dtype=np.float64).ravel()
        self.entry_bounds(lo, hi)  # validates the box
        sup = np.array([self._factor_sup(k, float(lo[c]), float(hi[c])) for k, c in self._factors])
        out = np.zeros(self.D)
        with np.errstate(invalid="ignore"):
            for i, coef, fids in self._terms:
                out[i] += abs(coef) * float(np.prod(sup[fids]))
        out[np.isnan(out)] = np.inf  # 0 * inf (a pole times a pinned coordinate): no finite bound claimed
        return out

    def lipschitz_bound(self, lo, hi) -> float:
        M = self.entry_bounds(lo, hi)
        if not bool(torch.isfinite(M).all()):
            return math.inf
        return float(torch.linalg.matrix_norm(M, ord=2))

    # ---- persistence ---------------------------------------------------------------------------------------
    def spec(self) -> dict:
        return {"type": self.TYPE, "variant": self.variant, "rotor_radius": self.rotor_radius,
                "names": self.names}

    @classmethod
    def from_spec(cls, spec: dict) -> QuadrotorDictionary:
        return cls(int(spec["variant"]), float(spec.get("rotor_radius", 0.1)))


def quadrotor_dictionary(variant: int = 47, rotor_radius: float = 0.1) -> QuadrotorDictionary:
    """The paper's 47-function dictionary, or the 51-function ground-effect one.

    Args:
        variant: 47 or 51.
        rotor_radius: r (m) of the ground-effect terms.

    Returns:
        The dictionary.
    """
    return QuadrotorDictionary(variant, rotor_radius)
