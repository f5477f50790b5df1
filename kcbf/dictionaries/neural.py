"""Neural dictionary: phi(x) = [1, x, f(x)], learned features f on a fixed input normalisation, with a
certified Lipschitz constant.

Construction. For the input coordinates I (default: all), the fixed normaliser s maps

    x_j  ->  (x_j - c_j) / h_j               (affine coordinate, c = (lo + hi) / 2, h = (hi - lo) / 2)
    x_j  ->  (cos x_j, sin x_j)               (angle coordinate, listed in `angle_coords`)

into T input slots, and N is an MLP  N(u) = W_L sigma(... sigma(W_1 u + b_1) ...) + b_L  with `depth` hidden
layers of `width` units and F = `features` outputs. The learned features are

    f(x) = vec( g(x) (x) a(x) ),   g_i(x) = r_i(x) N_i(s(x)),   a(x) = [1, cos x_m, sin x_m, ...]:

- the rest gate r(x) = G delta(x), delta_j = (x_j - x*_j) / h_j on the `rest_coords` R, with G (F, |R|)
  learned: every learned feature vanishes on the backup's rest set {x_R = x*_R} (Dubins: v = 0; a hovering
  quadrotor: zero velocity, rates and tilt, hover rotor speed). A Koopman eigenfunction with eigenvalue
  lambda != 1 vanishes on the equilibria (psi(x_e) = lambda psi(x_e)), and the conserved quantities (where a
  stopped car ends) are x plus such functions, so this is the structure of the lift, not an approximation
  of it: a stopped state maps to itself exactly. Without rest coordinates r = 1.
- the modulation a(x) by (cos, sin) of the `modulate_coords` (the heading of a planar robot): features
  N_i(v) cos theta, N_i(v) sin theta, the form of the displacement of a car whose path turns with it, which a
  tanh MLP fed (v, cos theta, sin theta) only approximates. Without modulation a = [1].

The constant and the state are part of phi, so C_x is an exact selector (`state_index` = 1..n); D = 1 + n +
F (1 + 2 |modulate_coords|).

Certified Lipschitz constants (w.r.t. the Euclidean norm). Since J_phi = [0; I; J_f],
||J_phi v||^2 = ||v||^2 + ||J_f v||^2 gives L = sqrt(1 + S^2) for any S >= sup ||J_f||.

- On a box (`lipschitz_bound(lo, hi)`, default the normaliser's box, i.e. the training data's range):
  S by interval bisection (`kcbf.dictionaries.interval.certify_sup_norm`): interval enclosures of J_f over
  cells of the box (pre-activation intervals, tanh slopes on them, products of intervals) are split until
  the certified max is within 2% of the largest ||J_f|| at a cell centre (or a cell budget is spent). On the
  coordinates f depends on only (Dubins: v and theta), so the bisection is two-dimensional there.
- Globally, for a plain lift (no gate, no modulation): with sigma 1-Lipschitz (tanh, softplus) and
  Ds(x) = G U(x), G = diag(g) with g = 1 / h_j on affine slots and 1 on angle slots and ||U(x)||_2 <= 1,
  ||J_N(x)||_2 <= L_N := ||W_L||_2 ... ||W_2||_2 ||W_1 G||_2 (`network_lipschitz`). The box certificate is
  the smaller of the two.

Spectral norms are computed by a float64 SVD (backward stable: error <= ~1e-15 ||W||) and the results
inflated by 1e-10 to 1e-9 relative to cover rounding: certificates, not estimates.
`kcbf.bounds.lipschitz.empirical_lipschitz` gives the empirical counterpart (largest Jacobian norm found by
sampling and gradient ascent).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

from kcbf.dictionaries import interval as iv
from kcbf.dictionaries.base import Dictionary

ACTIVATIONS = ("tanh", "softplus")
_ROUNDING = 1.0 + 1e-10


def _act(name: str, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """sigma(a) and sigma'(a)."""
    if name == "tanh":
        t = torch.tanh(a)
        return t, 1.0 - t * t
    return torch.nn.functional.softplus(a), torch.sigmoid(a)


def _act_np(name: str, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if name == "tanh":
        t = np.tanh(a)
        return t, 1.0 - t * t
    sp = np.logaddexp(0.0, a)
    return sp, 1.0 / (1.0 + np.exp(-a))


class InputNormaliser(nn.Module):
    """The fixed map s: affine scaling of the coordinates in `input_coords`, (cos, sin) of those also in
    `angle_coords`. Buffers `center` and `half_width` (n,) are set from the data box and saved in state_dicts.
    """

    def __init__(self, n: int, lo=None, hi=None, input_coords=None, angle_coords=()):
        super().__init__()
        self.n = int(n)
        coords = tuple(range(n)) if input_coords is None else tuple(int(j) for j in input_coords)
        angles = tuple(int(j) for j in angle_coords)
        if not coords or any(j < 0 or j >= n for j in coords) or len(set(coords)) != len(coords):
            raise ValueError(
                f"dictionary.input_coords: need distinct indices in [0, {n}), got {list(coords)}"
            )
        if any(j not in coords for j in angles):
            raise ValueError(
                f"dictionary.angle_coords: {list(angles)} must be among input_coords {list(coords)}"
            )
        self.input_coords, self.angle_coords = coords, angles
        lo = (
            torch.full((n,), -1.0, dtype=torch.float64)
            if lo is None
            else torch.as_tensor(lo, dtype=torch.float64)
        )
        hi = (
            torch.full((n,), 1.0, dtype=torch.float64)
            if hi is None
            else torch.as_tensor(hi, dtype=torch.float64)
        )
        if (
            lo.shape != (n,)
            or hi.shape != (n,)
            or not bool(torch.isfinite(lo).all() & torch.isfinite(hi).all())
        ):
            raise ValueError(f"dictionary: normalisation box lo, hi must be finite vectors of length {n}")
        half = (hi - lo) / 2
        half = torch.where(half > 1e-12, half, torch.ones_like(half))  # a coordinate constant on the data
        self.register_buffer("center", (hi + lo) / 2)
        self.register_buffer("half_width", half)
        # slot layout: for each input coordinate, 1 slot (affine) or 2 (cos, sin)
        slots = []
        for j in coords:
            if j in angles:
                slots.append((j, "cos"))
                slots.append((j, "sin"))
            else:
                slots.append((j, "affine"))
        self.slots = slots
        self.T = len(slots)

    def slot_gains(self) -> torch.Tensor:
        """g (T,): 1 / h_j on affine slots, 1 on angle slots (Ds = diag(g) U, ||U|| <= 1)."""
        return torch.stack(
            [
                1.0 / self.half_width[j] if kind == "affine" else torch.ones_like(self.half_width[0])
                for j, kind in self.slots
            ]
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, n) -> u (B, T) and Ds(x) (B, T, n)."""
        B = x.shape[0]
        cols, jac = [], x.new_zeros(B, self.T, self.n)
        for t, (j, kind) in enumerate(self.slots):
            if kind == "affine":
                cols.append((x[:, j] - self.center[j]) / self.half_width[j])
                jac[:, t, j] = 1.0 / self.half_width[j]
            elif kind == "cos":
                cols.append(torch.cos(x[:, j]))
                jac[:, t, j] = -torch.sin(x[:, j])
            else:
                cols.append(torch.sin(x[:, j]))
                jac[:, t, j] = torch.cos(x[:, j])
        return torch.stack(cols, dim=1), jac

    def forward_interval(self, x: iv.Interval) -> tuple[iv.Interval, iv.Interval]:
        """Enclosures of u and Ds over cells x (C, n) -> (C, T) and (C, T, n)."""
        C = x.mid.shape[0]
        um, ur = x.mid.new_zeros(C, self.T), x.mid.new_zeros(C, self.T)
        dm, dr = x.mid.new_zeros(C, self.T, self.n), x.mid.new_zeros(C, self.T, self.n)
        for t, (j, kind) in enumerate(self.slots):
            xj = x[:, j]
            if kind == "affine":
                um[:, t] = (xj.mid - self.center[j]) / self.half_width[j]
                ur[:, t] = xj.rad / self.half_width[j]
                dm[:, t, j] = 1.0 / self.half_width[j]
            else:
                val, der = (iv.cos(xj), iv.sin(xj)) if kind == "cos" else (iv.sin(xj), iv.cos(xj))
                um[:, t], ur[:, t] = val.mid, val.rad
                dm[:, t, j], dr[:, t, j] = (-der.mid, der.rad) if kind == "cos" else (der.mid, der.rad)
        return iv.Interval(um, ur), iv.Interval(dm, dr)

    def forward_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, h = self.center.detach().cpu().numpy(), self.half_width.detach().cpu().numpy()
        B = x.shape[0]
        u = np.empty((B, self.T))
        jac = np.zeros((B, self.T, self.n))
        for t, (j, kind) in enumerate(self.slots):
            if kind == "affine":
                u[:, t] = (x[:, j] - c[j]) / h[j]
                jac[:, t, j] = 1.0 / h[j]
            elif kind == "cos":
                u[:, t] = np.cos(x[:, j])
                jac[:, t, j] = -np.sin(x[:, j])
            else:
                u[:, t] = np.sin(x[:, j])
                jac[:, t, j] = np.cos(x[:, j])
        return u, jac


class MLP(nn.Module):
    """sigma-MLP with `depth` hidden layers; float64; deterministic init from `seed`."""

    def __init__(
        self,
        n_in: int,
        width: int,
        depth: int,
        n_out: int,
        activation: str = "tanh",
        seed: int = 0,
        out_gain: float = 1.0,
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"dictionary.activation: unknown {activation!r}; known: {', '.join(ACTIVATIONS)}"
            )
        self.activation = activation
        dims = [n_in] + [width] * depth + [n_out]
        gen = torch.Generator().manual_seed(int(seed))
        self.layers = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            lin = nn.Linear(a, b, dtype=torch.float64)
            bound = math.sqrt(6.0 / (a + b))  # Glorot uniform: keeps tanh units out of saturation
            gain = out_gain if i == len(dims) - 2 else 1.0
            with torch.no_grad():
                lin.weight.copy_(
                    gain * (2 * torch.rand(b, a, generator=gen, dtype=torch.float64) - 1) * bound
                )
                lin.bias.copy_(0.5 * (2 * torch.rand(b, generator=gen, dtype=torch.float64) - 1))
            self.layers.append(lin)

    def forward_with_jacobian(self, u: torch.Tensor, du: torch.Tensor | None):
        """u (B, T) and its Jacobian du (B, T, n) (or None) -> N (B, F) and dN (B, F, n)."""
        h, dh = u, du
        last = len(self.layers) - 1
        for i, lin in enumerate(self.layers):
            a = lin(h)
            da = None if dh is None else torch.matmul(lin.weight, dh)
            if i < last:
                h, s = _act(self.activation, a)
                dh = None if da is None else s[..., None] * da
            else:
                h, dh = a, da
        return h, dh

    def forward_np(self, u: np.ndarray, du: np.ndarray):
        h, dh = u, du
        last = len(self.layers) - 1
        for i, lin in enumerate(self.layers):
            W = lin.weight.detach().cpu().numpy()
            b = lin.bias.detach().cpu().numpy()
            a = h @ W.T + b
            da = np.matmul(W, dh)
            if i < last:
                h, s = _act_np(self.activation, a)
                dh = s[..., None] * da
            else:
                h, dh = a, da
        return h, dh

    def forward_interval(self, u: iv.Interval, du: iv.Interval) -> tuple[iv.Interval, iv.Interval]:
        """Enclosures of N and dN over cells, from those of u (C, T) and du (C, T, n)."""
        h, dh = u, du
        last = len(self.layers) - 1
        act = iv.tanh_with_slope if self.activation == "tanh" else iv.softplus_with_slope
        for i, lin in enumerate(self.layers):
            W, b = lin.weight.detach(), lin.bias.detach()
            a, da = iv.linear(h, W, b), iv.left_matmul(W, dh)
            if i < last:
                h, slope = act(a)
                dh = da * iv.Interval(slope.mid[..., None], slope.rad[..., None])
            else:
                h, dh = a, da
        return h, dh

    def lipschitz_factors(self, first_gain: torch.Tensor) -> list[float]:
        """Exact (SVD) spectral norms: ||W_1 diag(first_gain)||, ||W_2||, ..., ||W_L||."""
        out = []
        for i, lin in enumerate(self.layers):
            W = lin.weight.detach().to(torch.float64).cpu()
            if i == 0:
                W = W * first_gain.detach().cpu()[None]
            out.append(float(torch.linalg.matrix_norm(W, ord=2)))
        return out


class NeuralDictionary(Dictionary):
    """phi(x) = [1, x, f(x)] with f(x) = vec( (r(x) * N(s(x))) (x) a(x) ) (module docstring);
    D = 1 + n + features * (1 + 2 len(modulate_coords)).

    Args:
        n: state dimension.
        width: MLP hidden width.
        depth: number of hidden layers.
        features: number of MLP outputs F.
        activation: "tanh" or "softplus" (both 1-Lipschitz, smooth).
        lo: (n,) lower corner of the box fixing the normaliser (the training data's range); default -1.
        hi: (n,) upper corner; default 1.
        input_coords: coordinates the MLP sees (default all); e.g. Dubins [2, 3] (v, theta): the flow is
            invariant to translations, so X and Y enter only through the state block.
        angle_coords: input coordinates fed as (cos, sin).
        seed: initialisation seed.
        rest_coords: coordinates of the backup's rest set (e.g. Dubins [2]: v = 0); () for no gate.
        rest_values: their values on the rest set (default 0).
        modulate_coords: angle coordinates whose (cos, sin) multiply the features (e.g. Dubins [3]: theta).

    Raises:
        ValueError: width, depth or features not an integer >= 1, n < 1, bad coordinates or activation.
    """

    constant_index = 0

    def __init__(
        self,
        n: int,
        width: int = 32,
        depth: int = 2,
        features: int = 16,
        activation: str = "tanh",
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
        input_coords: Sequence[int] | None = None,
        angle_coords: Sequence[int] = (),
        seed: int = 0,
        rest_coords: Sequence[int] = (),
        rest_values: ArrayLike | None = None,
        modulate_coords: Sequence[int] = (),
    ):
        super().__init__()
        for key, val, least in (("width", width, 1), ("depth", depth, 1), ("features", features, 1)):
            if int(val) != val or int(val) < least:
                raise ValueError(f"dictionary.{key}: must be an integer >= {least}, got {val}")
        if n < 1:
            raise ValueError(f"dictionary: state dimension must be >= 1, got {n}")
        self.n = int(n)
        self.width, self.depth, self.features = int(width), int(depth), int(features)
        self.activation = activation
        self.norm = InputNormaliser(n, lo, hi, input_coords, angle_coords)
        self.net = MLP(self.norm.T, self.width, self.depth, self.features, activation, seed)
        self.rest_coords = _coords(rest_coords, n, "rest_coords")
        self.modulate_coords = _coords(modulate_coords, n, "modulate_coords")
        m = len(self.rest_coords)
        values = np.zeros(m) if rest_values is None else np.asarray(rest_values, dtype=np.float64)
        if values.shape != (m,) or not np.isfinite(values).all():
            raise ValueError(f"dictionary.rest_values: need {m} finite values (one per rest coordinate)")
        self.register_buffer("rest_value", torch.as_tensor(values.copy()))
        if m:
            gen = torch.Generator().manual_seed(int(seed) + 7717)
            w = torch.randn(self.features, m, generator=gen, dtype=torch.float64) / math.sqrt(m)
            self.gate = nn.Parameter(w)
        else:
            self.gate = None
        self.P = 1 + 2 * len(self.modulate_coords)
        self.D = 1 + self.n + self.features * self.P
        self.register_buffer("_state_index", torch.arange(1, self.n + 1))
        mods = [""] + [f"*{f}(x{j})" for j in self.modulate_coords for f in ("cos", "sin")]
        self.names = ["1"] + [f"x{j}" for j in range(n)]
        self.names += [f"nn{i}{mod}" for i in range(self.features) for mod in mods]

    @property
    def state_index(self) -> torch.Tensor:
        return self._state_index

    @property
    def plain(self) -> bool:
        """f = N(s(x)): no rest gate, no modulation (the global product certificate applies)."""
        return self.gate is None and not self.modulate_coords

    # ---- the map --------------------------------------------------------------------------------------
    def _rest_deviation(self, x: torch.Tensor) -> torch.Tensor:
        """delta (B, m): (x_j - rest_j) / h_j on the rest coordinates."""
        idx = list(self.rest_coords)
        return (x[:, idx] - self.rest_value) / self.norm.half_width[idx]

    def _gate_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """d r / dx (F, n): the gate is linear, r = gate @ delta."""
        G = x.new_zeros(self.features, self.n)
        G[:, list(self.rest_coords)] = self.gate / self.norm.half_width[list(self.rest_coords)]
        return G

    def _modulation(self, x: torch.Tensor, with_jacobian: bool):
        """a (B, P) = [1, cos x_j, sin x_j, ...] and da (B, P, n)."""
        B = x.shape[0]
        cols, jac = [torch.ones_like(x[:, 0])], x.new_zeros(B, self.P, self.n)
        for i, j in enumerate(self.modulate_coords):
            c, s = torch.cos(x[:, j]), torch.sin(x[:, j])
            cols += [c, s]
            jac[:, 1 + 2 * i, j] = -s
            jac[:, 2 + 2 * i, j] = c
        return torch.stack(cols, dim=1), (jac if with_jacobian else None)

    def _features(self, x: torch.Tensor, with_jacobian: bool):
        """f (B, F P) and, if asked, df/dx (B, F P, n)."""
        u, du = self.norm(x)
        N, dN = self.net.forward_with_jacobian(u, du if with_jacobian else None)
        if self.gate is not None:
            r = self._rest_deviation(x) @ self.gate.T  # (B, F)
            if dN is not None:
                dN = dN * r[:, :, None] + N[:, :, None] * self._gate_jacobian(x)[None]
            N = N * r
        if not self.modulate_coords:
            return N, dN
        B = x.shape[0]
        a, da = self._modulation(x, with_jacobian)
        f = (N[:, :, None] * a[:, None, :]).reshape(B, -1)
        if dN is None:
            return f, None
        df = dN[:, :, None, :] * a[:, None, :, None] + N[:, :, None, None] * da[:, None, :, :]
        return f, df.reshape(B, -1, self.n)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """phi(x): (B, n) -> (B, D)."""
        f, _ = self._features(x, with_jacobian=False)
        return torch.cat((torch.ones_like(x[:, :1]), x, f), dim=1)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic (chain and product rules through the layers), (B, n) -> (B, D, n)."""
        _, df = self._features(x, with_jacobian=True)
        B = x.shape[0]
        eye = torch.eye(self.n, dtype=x.dtype, device=x.device).expand(B, self.n, self.n)
        return torch.cat((x.new_zeros(B, 1, self.n), eye, df), dim=1)

    # numpy fast path (the filter's per-step path, `KoopmanModel.predict_np`; checked against torch in tests)
    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """(B, n) float64 numpy -> phi (B, D) and, if asked, d phi/dx (B, D, n)."""
        u, du = self.norm.forward_np(x)
        N, dN = self.net.forward_np(u, du)
        B = x.shape[0]
        if self.gate is not None:
            idx = list(self.rest_coords)
            h = self.norm.half_width.detach().cpu().numpy()[idx]
            gate = self.gate.detach().cpu().numpy()
            r = ((x[:, idx] - self.rest_value.detach().cpu().numpy()) / h) @ gate.T
            G = np.zeros((self.features, self.n))
            G[:, idx] = gate / h[None]
            dN = dN * r[:, :, None] + N[:, :, None] * G[None]
            N = N * r
        if self.modulate_coords:
            a = np.ones((B, self.P))
            da = np.zeros((B, self.P, self.n))
            for i, j in enumerate(self.modulate_coords):
                cj, sj = np.cos(x[:, j]), np.sin(x[:, j])
                a[:, 1 + 2 * i], a[:, 2 + 2 * i] = cj, sj
                da[:, 1 + 2 * i, j], da[:, 2 + 2 * i, j] = -sj, cj
            f = (N[:, :, None] * a[:, None, :]).reshape(B, -1)
            dN = (dN[:, :, None, :] * a[:, None, :, None] + N[:, :, None, None] * da[:, None, :, :]).reshape(
                B, -1, self.n
            )
            N = f
        z = np.concatenate((np.ones((B, 1)), x, N), axis=1)
        if not jacobian:
            return z, None
        J = np.zeros((B, self.D, self.n))
        J[:, 1 + np.arange(self.n), np.arange(self.n)] = 1.0
        J[:, 1 + self.n :] = dN
        return z, J

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        return self.features_and_jacobian_np(x, jacobian=False)[0]

    def jacobian_np(self, x: np.ndarray) -> np.ndarray:
        return self.features_and_jacobian_np(x)[1]

    # ---- certificates ---------------------------------------------------------------------------------
    def network_lipschitz(self) -> float:
        """Certified L_N of the MLP on all of R^n: the product of its layers' spectral norms (first layer with
        the normaliser's gains folded in)."""
        factors = self.net.lipschitz_factors(self.norm.slot_gains())
        return float(np.prod(factors)) * _ROUNDING ** len(factors)

    def network_lipschitz_sdp(self) -> float | None:
        """Certified L_N of the MLP on all of R^n by LipSDP (`kcbf.dictionaries.lipsdp`: tanh and softplus
        are slope-restricted in [0, 1]), first layer with the normaliser's gains folded in; None when the
        SDP's multipliers do not verify."""
        from kcbf.dictionaries.lipsdp import lipsdp_bound

        g = self.norm.slot_gains().detach().cpu().to(torch.float64)
        Ws = [lin.weight.detach().cpu().to(torch.float64) for lin in self.net.layers]
        Ws[0] = Ws[0] * g[None]
        return lipsdp_bound([W.numpy() for W in Ws])

    def active_coords(self) -> list[int]:
        """The coordinates f depends on (the MLP's inputs, the rest and modulation coordinates)."""
        return sorted(set(self.norm.input_coords) | set(self.rest_coords) | set(self.modulate_coords))

    def _feature_enclosure(self, lo: torch.Tensor, hi: torch.Tensor) -> iv.Interval:
        """Enclosure of df/dx (C, F P, n) over the cells [lo, hi] (C, n)."""
        x = iv.Interval.from_bounds(lo, hi)
        u, du = self.norm.forward_interval(x)
        N, dN = self.net.forward_interval(u, du)
        if self.gate is not None:
            idx = list(self.rest_coords)
            h = self.norm.half_width[idx]
            delta = iv.Interval((x.mid[:, idx] - self.rest_value) / h, x.rad[:, idx] / h)
            r = iv.linear(delta, self.gate.detach())  # (C, F)
            G = self._gate_jacobian(lo).detach()  # constant (F, n)
            dN = dN * iv.Interval(r.mid[:, :, None], r.rad[:, :, None]) + iv.Interval(
                N.mid[:, :, None] * G[None], N.rad[:, :, None] * G.abs()[None]
            )
            N = N * r
        if not self.modulate_coords:
            return dN
        C = lo.shape[0]
        ones = torch.ones_like(lo[:, 0])
        am, ar = [ones], [torch.zeros_like(ones)]
        dam, dar = lo.new_zeros(C, self.P, self.n), lo.new_zeros(C, self.P, self.n)
        for i, j in enumerate(self.modulate_coords):
            c, s = iv.cos(x[:, j]), iv.sin(x[:, j])
            am += [c.mid, s.mid]
            ar += [c.rad, s.rad]
            dam[:, 1 + 2 * i, j], dar[:, 1 + 2 * i, j] = -s.mid, s.rad
            dam[:, 2 + 2 * i, j], dar[:, 2 + 2 * i, j] = c.mid, c.rad
        a = iv.Interval(torch.stack(am, 1), torch.stack(ar, 1))
        da = iv.Interval(dam, dar)
        df = dN[:, :, None, :] * a[:, None, :, None] + N[:, :, None, None] * da[:, None, :, :]
        return df.reshape(C, -1, self.n)

    def lipschitz_certificate(
        self,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
        tol: float = 0.02,
        max_cells: int = 20_000,
        sdp: bool = True,
    ) -> dict:
        """Certified Lipschitz constant of phi on the box by interval bisection (`interval.certify_sup_norm`
        on J_f over the coordinates f depends on), with the global product and LipSDP bounds for a plain lift.

        Args:
            lo: (n,) lower corner (default: the normaliser's box, i.e. the training data's range).
            hi: (n,) upper corner.
            tol: relative gap between the certified and the best lower bound at which bisection stops.
            max_cells: cell budget of the bisection.
            sdp: also try the LipSDP certificate (`network_lipschitz_sdp`; plain lifts only).

        Returns:
            {"L": certified L = sqrt(1 + S^2) with S >= sup ||J_f||, the least of: "L_product" (the global
            product bound; plain lifts, +inf otherwise), "L_sdp" (global LipSDP; plain lifts, +inf otherwise
            or when the SDP does not verify) and the bisection's; "L_lower": sqrt(1 + max ||J_f(c)||^2) over
            the cell centres (a lower bound of the true constant), "cells", "converged"}.
        """
        lo, hi = self._box(lo, hi)
        act = self.active_coords()
        dev = self.rest_value.device
        lo_t = torch.as_tensor(lo, dtype=torch.float64, device=dev)
        hi_t = torch.as_tensor(hi, dtype=torch.float64, device=dev)
        mid = (lo_t + hi_t) / 2

        def full(xa: torch.Tensor) -> torch.Tensor:
            x = mid.expand(xa.shape[0], self.n).clone()
            x[:, act] = xa
            return x

        def point(xa: torch.Tensor) -> torch.Tensor:
            _, df = self._features(full(xa), with_jacobian=True)
            return df[:, :, act]

        def enclosure(a: torch.Tensor, b: torch.Tensor) -> iv.Interval:
            J = self._feature_enclosure(full(a), full(b))
            return J[:, :, act]

        with torch.no_grad():
            res = iv.certify_sup_norm(point, enclosure, lo_t[act], hi_t[act], tol=tol, max_cells=max_cells)
        L_prod = math.sqrt(1.0 + self.network_lipschitz() ** 2) * _ROUNDING if self.plain else math.inf
        L_box = math.sqrt(1.0 + res["upper"] ** 2) * _ROUNDING
        L_sdp = math.inf
        if self.plain and sdp:
            LN = self.network_lipschitz_sdp()
            L_sdp = math.inf if LN is None else math.sqrt(1.0 + LN**2) * _ROUNDING
        return {
            "L": min(L_box, L_prod, L_sdp),
            "L_product": L_prod,
            "L_sdp": L_sdp,
            "L_lower": math.sqrt(1.0 + res["lower"] ** 2),
            "cells": res["cells"],
            "converged": res["converged"],
        }

    def _box(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        c = self.norm.center.detach().cpu().numpy()
        h = self.norm.half_width.detach().cpu().numpy()
        lo = c - h if lo is None else np.asarray(lo, dtype=np.float64)
        hi = c + h if hi is None else np.asarray(hi, dtype=np.float64)
        if (
            lo.shape != (self.n,)
            or hi.shape != (self.n,)
            or np.any(hi < lo)
            or not np.isfinite(lo).all()
            or not np.isfinite(hi).all()
        ):
            raise ValueError(f"lipschitz_bound: expected a finite box lo <= hi of length {self.n}")
        return lo, hi

    def lipschitz_bound(self, lo=None, hi=None) -> float:
        """Certified Lipschitz constant of phi on the box [lo, hi] (default: the training data's box), see
        `lipschitz_certificate`."""
        return self.lipschitz_certificate(lo, hi)["L"]

    # ---- persistence ----------------------------------------------------------------------------------
    def spec(self) -> dict:
        return {
            "type": "neural",
            "n": self.n,
            "width": self.width,
            "depth": self.depth,
            "features": self.features,
            "activation": self.activation,
            "input_coords": list(self.norm.input_coords),
            "angle_coords": list(self.norm.angle_coords),
            "rest_coords": list(self.rest_coords),
            "modulate_coords": list(self.modulate_coords),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> NeuralDictionary:
        """The dictionary `spec` describes (its normaliser box, rest values and weights come with the
        state_dict); specs written before the rest gate and modulation rebuild a plain lift."""
        rest = list(spec.get("rest_coords", []))
        return cls(
            spec["n"],
            spec["width"],
            spec["depth"],
            spec["features"],
            spec["activation"],
            input_coords=spec["input_coords"],
            angle_coords=spec["angle_coords"],
            rest_coords=rest,
            rest_values=np.zeros(len(rest)),
            modulate_coords=spec.get("modulate_coords", []),
        )


def _coords(values: Sequence[int], n: int, key: str) -> tuple[int, ...]:
    out = tuple(int(j) for j in values)
    if any(j < 0 or j >= n for j in out) or len(set(out)) != len(out):
        raise ValueError(f"dictionary.{key}: need distinct indices in [0, {n}), got {list(out)}")
    return out
