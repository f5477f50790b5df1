"""`GatedDictionary`: one Koopman model per band of one coordinate, blended by a smooth partition of unity.

    psi(x) = [w_1(x) phi(x); ...; w_P(x) phi(x)],   w_p >= 0,  sum_p w_p = 1,
    A = blockdiag(A_1, ..., A_P),                   C_x = [C_phi, ..., C_phi],

so  x_hat_k(x) = sum_p w_p(x) C_phi A_p^k phi(x):  each block is an ordinary EDMD model of the base
dictionary phi, fitted on the samples of its own band (`kcbf.koopman.edmd.fit_gated`), and the start state
picks the blend. It is still one linear lifted system (z+ = A z, x = C_x z), so predictions, sensitivities
Q_k = C_x A^k dpsi/dx, bounds and checkpoints work unchanged.

Why (the quadrotor landing): the ground effect is a strongly nonlinear function of the altitude z that the
47 functions cannot represent; least squares then uses z itself as a stand-in, and the fitted altitude
dynamics of a hovering quadrotor drift with the altitude. A second block fitted on z > 0.5 m only removes
most of that drift while the near-ground block is kept (docs/landing.md has the figures).

The weights are smooth steps in coordinate `coord`: with s_p = S((x_c - e_p) / (2 width) + 1/2) for the sorted
edges e_1 < ... < e_{P-1}, S(t) = 3 t^2 - 2 t^3 on [0, 1] (0 below, 1 above: C^1),
w_1 = 1 - s_1,  w_p = s_{p-1} - s_p,  w_P = s_{P-1}. Outside e_p -+ width a block has weight exactly 0 or 1: a
block is never evaluated (with a small weight) far outside the band it was fitted on, where its predictions
are meaningless (a logistic gate's tails let such a block into the sensitivities near the pad).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from kcbf._imports import class_path, import_class
from kcbf.dictionaries.base import Dictionary


class GatedDictionary(Dictionary):
    """P blocks of one base dictionary, blended by smooth steps in one coordinate (module docstring).

    Args:
        base: the dictionary phi of every block (D_phi functions); psi has P D_phi.
        coord: the state coordinate the bands are on (the quadrotor's altitude: 2).
        edges: the P - 1 band edges, increasing (one number: two blocks).
        width: half the width of each blend (same unit as the coordinate), > 0.

    Raises:
        ValueError: edges not finite and increasing, coord not a state index, width not positive.
    """

    TYPE = "gated"

    def __init__(self, base: Dictionary, coord: int, edges: Sequence[float] | float, width: float):
        super().__init__()
        edges = [float(e) for e in (edges if isinstance(edges, (list, tuple)) else [edges])]
        increasing = all(b > a for a, b in zip(edges, edges[1:], strict=False))
        if not edges or any(not math.isfinite(e) for e in edges) or not increasing:
            raise ValueError(f"dictionary.edges: need one or more finite, increasing band edges, got {edges}")
        if isinstance(coord, bool) or not isinstance(coord, (int, np.integer)) or not 0 <= coord < base.n:
            raise ValueError(f"dictionary.coord: must be a state index in [0, {base.n}), got {coord!r}")
        if isinstance(width, bool) or not (
            isinstance(width, (int, float)) and math.isfinite(width) and width > 0
        ):
            raise ValueError(f"dictionary.width: must be a positive number, got {width!r}")
        self.base, self.coord, self.edges, self.width = base, int(coord), edges, float(width)
        self.n, self.P = base.n, len(edges) + 1
        self.D = self.P * base.D

    # ---- weights -------------------------------------------------------------------------------------------
    def weights_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, n) -> w (B, P) and dw / dx_coord (B, P)."""
        t = (x[:, self.coord, None] - np.asarray(self.edges)[None]) / (2 * self.width) + 0.5
        t = np.clip(t, 0.0, 1.0)
        s = t * t * (3.0 - 2.0 * t)  # smoothstep: C^1, exactly 0 / 1 outside edge -+ width
        ds = 6.0 * t * (1.0 - t) / (2 * self.width)
        one, zero = np.ones((x.shape[0], 1)), np.zeros((x.shape[0], 1))
        S, dS = np.concatenate((one, s, zero), 1), np.concatenate((zero, ds, zero), 1)
        return S[:, :-1] - S[:, 1:], dS[:, :-1] - dS[:, 1:]

    def weights(self, x: torch.Tensor) -> torch.Tensor:
        """(B, n) -> w (B, P), differentiable."""
        t = (x[:, self.coord, None] - x.new_tensor(self.edges)[None]) / (2 * self.width) + 0.5
        t = torch.clamp(t, 0.0, 1.0)
        s = t * t * (3.0 - 2.0 * t)
        S = torch.cat((torch.ones_like(s[:, :1]), s, torch.zeros_like(s[:, :1])), 1)
        return S[:, :-1] - S[:, 1:]

    # ---- features ------------------------------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, n) -> (B, P D_phi)."""
        w = self.weights(x)
        return (w[:, :, None] * self.base(x)[:, None, :]).reshape(x.shape[0], self.D)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Exact (B, n) -> (B, P D_phi, n): w_p dphi/dx + phi (dw_p/dx)^T (the latter in column `coord`)."""
        z, J = self.features_and_jacobian_np(x.detach().cpu().numpy().astype(np.float64))
        return torch.from_numpy(J).to(x)

    def features_and_jacobian_np(self, x: np.ndarray, jacobian: bool = True):
        """numpy path: (B, n) float64 -> psi (B, D) and, if asked, dpsi/dx (B, D, n)."""
        B = x.shape[0]
        if hasattr(self.base, "features_and_jacobian_np"):
            phi, Jphi = self.base.features_and_jacobian_np(x, jacobian)
        else:
            with torch.no_grad():
                xt = torch.from_numpy(x)
                phi = self.base(xt).numpy()
                Jphi = self.base.jacobian(xt).numpy() if jacobian else None
        w, dw = self.weights_np(x)
        z = (w[:, :, None] * phi[:, None, :]).reshape(B, self.D)
        if not jacobian:
            return z, None
        J = w[:, :, None, None] * Jphi[:, None]  # (B, P, D_phi, n)
        J[..., self.coord] += dw[:, :, None] * phi[:, None, :]
        return z, J.reshape(B, self.D, self.n)

    def forward_np(self, x: np.ndarray) -> np.ndarray:
        return self.features_and_jacobian_np(x, jacobian=False)[0]

    @property
    def state_index(self) -> torch.Tensor:
        raise NotImplementedError(
            "dictionary=gated: x is the sum of the blocks' state features (w_p x), not one feature; "
            "use selector()"
        )

    def selector(self) -> torch.Tensor:
        """C_x (n, P D_phi) = [C_phi, ..., C_phi]: sum_p w_p x = x."""
        return torch.cat([self.base.selector()] * self.P, dim=1)

    def block(self, p: int) -> slice:
        """The features of block p in psi."""
        return slice(p * self.base.D, (p + 1) * self.base.D)

    # ---- certified Lipschitz constant ----------------------------------------------------------------------
    def lipschitz_bound(self, lo, hi) -> float:
        """Sound on the box [lo, hi]: ||dpsi/dx|| <= ||[w_p Jphi]_p|| + ||[phi dw_p^T]_p||
        <= L_phi sqrt(sum w_p^2) + sup||phi|| ||dw||  <= L_phi + sup||phi|| sqrt(sum_p sup|dw_p|^2),
        with sup|dw_p| <= 3 / (4 width) for the two end blocks and 3 / (2 width) for the inner ones (the sum
        of two steps); sup||phi|| from the base's `feature_sup` (inf when the base has none)."""
        L = float(self.base.lipschitz_bound(lo, hi))
        if not hasattr(self.base, "feature_sup"):
            return math.inf
        sup_phi = float(np.linalg.norm(np.asarray(self.base.feature_sup(lo, hi), dtype=np.float64)))
        if not (math.isfinite(L) and math.isfinite(sup_phi)):  # a pole (feature_sup's 0 * inf is NaN)
            return math.inf
        dw = [3.0 / (4 * self.width)] * 2 + [3.0 / (2 * self.width)] * (self.P - 2)
        return L + sup_phi * math.sqrt(sum(d * d for d in dw))

    # ---- persistence ---------------------------------------------------------------------------------------
    def spec(self) -> dict:
        """The bands and the base, which is stored as its class and spec (any dictionary class can be one)."""
        base = {"class": class_path(type(self.base)), "spec": self.base.spec()}
        return {"type": self.TYPE, "base": base, "coord": self.coord, "edges": list(self.edges),
                "width": self.width}

    @classmethod
    def from_spec(cls, spec: dict) -> GatedDictionary:
        """Imports the base's class (`kcbf.load_controller` has checked that it may) and rebuilds it from its
        spec; the base's tensors are part of this dictionary's state_dict."""
        base_cls = import_class(spec["base"]["class"])
        if not (isinstance(base_cls, type) and issubclass(base_cls, Dictionary)):
            raise ValueError(f"dictionary.spec.base.class: {spec['base']['class']} is not a Dictionary class")
        return cls(base_cls.from_spec(spec["base"]["spec"]), int(spec["coord"]), list(spec["edges"]),
                   float(spec["width"]))
