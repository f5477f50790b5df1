"""Neural dictionary: phi(x) = [1, x, N(s(x))], an MLP on a fixed input normalisation, with a certified
Lipschitz constant.

Construction. For the input coordinates I (default: all), the fixed normaliser s maps

    x_j  ->  (x_j - c_j) / h_j               (affine coordinate, c = (lo + hi) / 2, h = (hi - lo) / 2)
    x_j  ->  (cos x_j, sin x_j)               (angle coordinate, listed in `angle_coords`)

into T input slots, and N is an MLP  N(u) = W_L sigma(... sigma(W_1 u + b_1) ...) + b_L  with `depth` hidden
layers of `width` units and `features` outputs. The constant and the state are part of phi, so C_x is an
exact selector (`state_index` = 1..n).

Certified Lipschitz constant (w.r.t. the Euclidean norm, on all of R^n, so the box is not needed).
Write the Jacobian of s as Ds(x) = G U(x), G = diag(g) with g = 1 / h_j on affine slots and 1 on angle slots,
and U(x) whose columns are unit vectors (e_slot, or (-sin x_j, cos x_j) on the two slots of an angle) with
disjoint supports, or zero for coordinates the MLP does not see: ||U(x)||_2 <= 1. With sigma 1-Lipschitz
(tanh, softplus),

    ||J_N(x)||_2 <= L_N := ||W_L||_2 ... ||W_2||_2 ||W_1 G||_2,

and since J_phi = [0; I; J_N],  ||J_phi v||^2 = ||v||^2 + ||J_N v||^2  gives

    L = sqrt(1 + L_N^2).

Spectral norms are computed by a float64 SVD (backward stable: error <= ~1e-15 ||W||) and inflated by
1e-10 relative to cover rounding: a certificate, not an estimate. `kcbf.bounds.lipschitz.empirical_lipschitz`
gives the empirical counterpart (largest Jacobian norm found by sampling and gradient ascent).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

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
    """phi(x) = [1, x, N(s(x))] (D = 1 + n + features).

    Args:
        n: state dimension.
        width: MLP hidden width.
        depth: number of hidden layers.
        features: number of learned features.
        activation: "tanh" or "softplus" (both 1-Lipschitz, smooth).
        lo: (n,) lower corner of the box fixing the normaliser (the training data's range); default -1.
        hi: (n,) upper corner; default 1.
        input_coords: coordinates the MLP sees (default all); e.g. Dubins [2, 3] (v, theta): the flow is
            invariant to translations, so X and Y enter only through the state block.
        angle_coords: input coordinates fed as (cos, sin).
        seed: initialisation seed.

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
        self.D = 1 + self.n + self.features
        self.register_buffer("_state_index", torch.arange(1, self.n + 1))
        self.names = ["1"] + [f"x{j}" for j in range(n)] + [f"nn{i}" for i in range(self.features)]

    @property
    def state_index(self) -> torch.Tensor:
        return self._state_index

    def _features(self, x: torch.Tensor, with_jacobian: bool):
        u, du = self.norm(x)
        return self.net.forward_with_jacobian(u, du if with_jacobian else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        N, _ = self._features(x, with_jacobian=False)
        return torch.cat((torch.ones_like(x[:, :1]), x, N), dim=1)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic (chain rule through the layers), (B, n) -> (B, D, n)."""
        _, dN = self._features(x, with_jacobian=True)
        B = x.shape[0]
        eye = torch.eye(self.n, dtype=x.dtype, device=x.device).expand(B, self.n, self.n)
        return torch.cat((x.new_zeros(B, 1, self.n), eye, dN), dim=1)

    # numpy fast path (the filter's per-step path, `KoopmanModel.predict_np`; checked against torch in tests)
    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """(B, n) float64 numpy -> phi (B, D) and, if asked, d phi/dx (B, D, n)."""
        u, du = self.norm.forward_np(x)
        N, dN = self.net.forward_np(u, du)
        B = x.shape[0]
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

    def network_lipschitz(self) -> float:
        """Certified L_N (see the module docstring)."""
        factors = self.net.lipschitz_factors(self.norm.slot_gains())
        return float(np.prod(factors)) * _ROUNDING ** len(factors)

    def lipschitz_bound(self, lo=None, hi=None) -> float:
        """Certified on all of R^n (the box, if given, is only checked for shape)."""
        if lo is not None and np.shape(lo) != (self.n,):
            raise ValueError(f"lipschitz_bound: expected a box of length {self.n}")
        if hi is not None and np.shape(hi) != (self.n,):
            raise ValueError(f"lipschitz_bound: expected a box of length {self.n}")
        LN = self.network_lipschitz()
        return math.sqrt(1.0 + LN * LN) * _ROUNDING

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
        }

    @classmethod
    def from_spec(cls, spec: dict) -> NeuralDictionary:
        return cls(
            spec["n"],
            spec["width"],
            spec["depth"],
            spec["features"],
            spec["activation"],
            input_coords=spec["input_coords"],
            angle_coords=spec["angle_coords"],
        )
