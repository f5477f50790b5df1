"""`ErrorBound`: a sound and usable bound on ||Phi_k(x) - x_hat_k(x)|| on chosen output components.

Proposition 2 of the paper splits the k-step error at a data point x_d. Written with every computable term
computed (SPEC §1.4), and with a symmetry g of the flow (Phi(g y) = g Phi(y)) that moves x_d to the anchor
x_d' = g x_d agreeing with x in every equivariant coordinate:

    Xi_k(x) = Phi_k(x) - x_hat_k(x)
            = [Phi_k(x) - Phi_k(x_d')] + [g Phi_k(x_d) - x_hat_k(x)].

The second bracket is known exactly online: Phi_k(x_d) is the *recorded* true future of the anchor (data
trajectories are recorded K steps past every anchor), carried by g into the frame of x. The first bracket is
a difference of true flows from two states that differ only in the non-equivariant `distance_coords`, so

    ||Xi_k(x)|| <= || g Phi_k(x_d) - x_hat_k(x) || + sum_j G_kj |x_j - x_d,j| + jump_k,

with G the flow gains (certified by the backup policy, or estimated and flagged) and jump_k the size of any
discontinuity of the sampled flow. Every anchor gives a valid bound, so the minimum over the C nearest anchors
is valid too. Outside the policy's certified region the bound is +inf (the filter then cannot certify and
falls back to the backup).

First-order flow term (optional, `first_order`). For anchors that also store the TRUE sensitivity
S_a,k = dPhi_k/dx at x_a (distance coordinates only, from the simulator's variational equation), the first
bracket is S_a,k delta + R_k with delta = x - x_a' and ||R_k|| <= M_k / 2 (sum_j w_j |delta_j|)^2, so

    ||Xi_k(x)|| <= || g Phi_k(x_d) + S_a,k delta - x_hat_k(x) || + M_k / 2 (sum_j w_j |delta_j|)^2,

the linear part computed exactly and only the second-order remainder bounded (M_k estimated from pairs of
nearby anchors and flagged like estimated gains; w the k = K flow gains, so the distance is in metres). Both
kinds of candidates give valid bounds; the minimum is taken over all of them.

Groups (optional, `groups`): the same minimum with the model terms restricted to a subset of the components
(e.g. z alone and x, y alone), each also capped by the whole-output bound; `evaluate` then returns them in
info["parts"].

`prop2` evaluates the paper's bound with the corrected residual sum, for comparison:
    ||C_h A^k|| L mu + eps_max sum_{i=0}^{k-1} ||C_h A^i|| + sum_j G_kj |x_j - x_d,j|,
with mu the full-state distance to the nearest data point, L a certified Lipschitz constant of phi on the
data box and eps_max the largest *lifted* one-step residual on the data.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree


class ErrorBound:
    """Online evaluation of the bound from stored constants (float64; numpy inside, for speed).

    Args:
        components: output coordinates bounded (e.g. (0, 1) = position).
        symmetry: a `kcbf.systems.symmetry.Symmetry`.
        anchors: (N, n) data states with a recorded K-step future.
        rel_future: (N, K+1, p) that future in each anchor's own frame (`symmetry.relative`).
        gains: (K+1, c) flow gains for `symmetry.distance_coords`; jump: (K+1,).
        gains_certified: whether gains are certificates (policy) or estimates.
        region_fn: callable torch (B, n) -> (B,) bool, states where the gains hold.
        n_candidates: anchors tried per query.
        ood_distance: weighted distance (metres of bound at k = K) above which a state is flagged as far
            from the data.
        prop2: optional dict with norms (K+1,), L, eps_max, data (M, n), gains_full (K+1, n), jump.
        first_order: optional dict with index (N1,) anchors that have sensitivities, S (N1, K+1, p, c)
            (float32), M (K+1,) remainder constants, weights (c,) of the remainder's distance.
        groups: optional {name: indices into components} bounded separately (info["parts"]).
    """

    def __init__(self, components, symmetry, anchors, rel_future, gains, jump, gains_certified: bool,
                 region_fn, n_candidates: int = 8, ood_distance: float = math.inf, prop2: dict | None = None,
                 first_order: dict | None = None, groups: dict | None = None):
        self.components = tuple(int(c) for c in components)
        self.symmetry = symmetry
        self.anchors = _np(anchors)
        self.rel_future = _np(rel_future)
        self.gains = _np(gains)
        self.jump = _np(jump)
        self.gains_certified = bool(gains_certified)
        self.region_fn = region_fn
        self.K = self.rel_future.shape[1] - 1
        self.n_candidates = int(min(n_candidates, self.anchors.shape[0]))
        if self.n_candidates < 1:
            raise ValueError("bound.n_candidates: must be >= 1")
        self.ood_distance = float(ood_distance)
        self.prop2_data = None if prop2 is None else {k: (_np(v) if isinstance(v, torch.Tensor) else v)
                                                      for k, v in prop2.items()}
        self.dcoords = list(symmetry.distance_coords)
        self.periods = np.asarray(symmetry.periods, dtype=np.float64)
        w = self.gains[-1].copy() if self.dcoords else np.zeros(0)
        w[~(w > 0)] = 1e-12
        self.weights = w
        self._tree = cKDTree(self._embed(self.anchors)) if self.dcoords else None
        self._full_tree = None
        # output groups bounded separately (indices into `components`), e.g. {"xy": [0, 1], "z": [2]}
        self.groups = {str(g): [int(i) for i in v] for g, v in (groups or {}).items()}
        self.first_order = None
        if first_order is not None:
            fo = {k: (_np(v) if k != "S" else np.asarray(v.numpy() if isinstance(v, torch.Tensor) else v,
                                                           dtype=np.float32)) for k, v in first_order.items()}
            fo["index"] = fo["index"].astype(np.int64)
            if fo["S"].shape != (fo["index"].size, self.K + 1, len(self.components), len(self.dcoords)):
                raise ValueError(f"bound.first_order: sensitivities of shape {fo['S'].shape} do not match "
                                 f"{fo['index'].size} anchors x {self.K + 1} steps x {len(self.components)} x "
                                 f"{len(self.dcoords)}")
            self.first_order = fo
            self._fo_tree = cKDTree(self._embed(self.anchors[fo["index"]]))

    # ---- nearest-anchor search -------------------------------------------------------------------------
    def _embed(self, x: np.ndarray) -> np.ndarray:
        cols = []
        for j, c in enumerate(self.dcoords):
            w, P = self.weights[j], self.periods[j]
            if P > 0:
                ang = 2 * math.pi * x[:, c] / P
                R = w * P / (2 * math.pi)
                cols += [R * np.cos(ang), R * np.sin(ang)]
            else:
                cols.append(w * x[:, c])
        return np.stack(cols, axis=1)

    def _candidates(self, x: np.ndarray) -> np.ndarray:
        if self._tree is None:
            return np.zeros((x.shape[0], 1), dtype=np.int64)
        _, idx = self._tree.query(self._embed(x), k=self.n_candidates)
        idx = np.asarray(idx, dtype=np.int64).reshape(x.shape[0], -1)
        # the tree answers len(anchors) for neighbours it cannot reach (distances overflowing to inf)
        return np.where(idx < self.anchors.shape[0], idx, idx[:, :1] % self.anchors.shape[0])

    def _coord_distance(self, x: np.ndarray, xa: np.ndarray) -> np.ndarray:
        """|x_j - xa_j| over distance coords with periodic wrap: x (B, n), xa (B, C, n) -> (B, C, c)."""
        d = x[:, None, self.dcoords] - xa[..., self.dcoords]
        P = self.periods
        if (P > 0).any():
            Ps = np.where(P > 0, P, 1.0)
            d = np.where(P > 0, d - Ps * np.floor(d / Ps + 0.5), d)
        return np.abs(d)

    # ---- the bound -------------------------------------------------------------------------------------
    def evaluate(self, x: torch.Tensor, xs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """x: (B, n), xs: (B, K+1, n) model predictions (torch) -> bound (B, K+1) and info (torch).

        info: mu (B,) weighted distance to the nearest anchor (metres of bound at k = K), nearest (B,)
        its index, in_region (B,), far_from_data (B,) mu > ood_distance.
        """
        e, info = self.evaluate_np(x.detach().numpy(), xs.detach().numpy(), self.region_fn(x).numpy())
        return torch.from_numpy(e), {k: torch.from_numpy(np.asarray(v)) for k, v in info.items()}

    def evaluate_np(self, x: np.ndarray, xs: np.ndarray, in_region: np.ndarray) -> tuple[np.ndarray, dict]:
        """numpy version of `evaluate` (the filter's per-step path); in_region (B,) bool.

        States outside the certified region, or whose prediction is not finite, get +inf (never NaN)
        without touching the anchor index."""
        B = x.shape[0]
        ok = in_region & np.isfinite(xs[:, :, self.components]).all(axis=(1, 2)) & np.isfinite(x).all(axis=1)
        if not ok.all():
            e = np.full((B, self.K + 1), np.inf)
            mu = np.full(B, np.inf)
            nearest = np.full(B, -1, dtype=np.int64)
            parts = {g: np.full((B, self.K + 1), np.inf) for g in self.groups}
            if ok.any():
                e_ok, info_ok = self.evaluate_np(x[ok], xs[ok], in_region[ok])
                e[ok], mu[ok], nearest[ok] = e_ok, info_ok["mu"], info_ok["nearest"]
                for g in parts:
                    parts[g][ok] = info_ok["parts"][g]
            info = {"mu": mu, "nearest": nearest, "in_region": in_region, "far_from_data": mu > self.ood_distance}
            if self.groups:
                info["parts"] = parts
            return e, info
        idx = self._candidates(x)  # (B, C)
        carried = self.symmetry.apply(x, self.rel_future[idx])  # (B, C, K+1, p)
        diff = carried - xs[:, None, :, self.components]
        model_term = np.sqrt(np.einsum("bckp,bckp->bck", diff, diff))
        dist = self._coord_distance(x, self.anchors[idx])  # (B, C, c)
        flow0 = dist @ self.gains.T + self.jump  # (B, C, K+1)
        total = model_term + flow0
        total[np.isnan(total)] = np.inf
        e = total.min(axis=1)
        mu = (dist @ self.weights).min(axis=1) if self.dcoords else np.zeros(B)
        info = {"mu": mu, "nearest": idx[:, 0], "in_region": in_region, "far_from_data": mu > self.ood_distance}
        fo = self._first_order_terms(x, xs) if self.first_order is not None else None
        if fo is not None:
            e = np.minimum(e, fo["total"])
        if self.groups:
            parts = {}
            for g, cols in self.groups.items():
                mt = np.sqrt(np.einsum("bckp,bckp->bck", diff[..., cols], diff[..., cols]))
                tg = mt + flow0
                tg[np.isnan(tg)] = np.inf
                eg = tg.min(axis=1)
                if fo is not None:
                    eg = np.minimum(eg, fo["parts"][g])
                parts[g] = np.minimum(eg, e)  # a bound on the whole output bounds every part
            info["parts"] = parts
        return e, info

    def _first_order_terms(self, x: np.ndarray, xs: np.ndarray) -> dict:
        """Candidates with a stored true sensitivity S (first-order flow term, the class docstring):
        || g Phi_k(x_a) + S_a,k delta - x_hat_k(x) || + M_k / 2 (sum_j w_j |delta_j|)^2, delta = (x - x_a) in
        the distance coordinates. Returns {"total": (B, K+1), "parts": {group: (B, K+1)}}."""
        fo = self.first_order
        C1 = int(min(self.n_candidates, fo["index"].size))
        _, j = self._fo_tree.query(self._embed(x), k=C1)
        j = np.asarray(j, dtype=np.int64).reshape(x.shape[0], -1)
        j = np.where(j < fo["index"].size, j, j[:, :1] % fo["index"].size)
        idx = fo["index"][j]  # (B, C1) anchor indices
        xa = self.anchors[idx]
        delta = x[:, None, self.dcoords] - xa[..., self.dcoords]  # (B, C1, c), signed
        P = self.periods
        if (P > 0).any():
            Ps = np.where(P > 0, P, 1.0)
            delta = np.where(P > 0, delta - Ps * np.floor(delta / Ps + 0.5), delta)
        carried = self.symmetry.apply(x, self.rel_future[idx])  # (B, C1, K+1, p)
        lin = np.einsum("bckpq,bcq->bckp", fo["S"][j].astype(np.float64), delta)  # S_a,k delta
        diff = carried + lin - xs[:, None, :, self.components]
        dw = np.abs(delta) @ fo["weights"]  # (B, C1) metres
        rem = 0.5 * fo["M"][None, None, :] * (dw**2)[:, :, None]  # (B, C1, K+1)
        total = np.sqrt(np.einsum("bckp,bckp->bck", diff, diff)) + rem
        total[np.isnan(total)] = np.inf
        out = {"total": total.min(axis=1), "parts": {}}
        for g, cols in self.groups.items():
            tg = np.sqrt(np.einsum("bckp,bckp->bck", diff[..., cols], diff[..., cols])) + rem
            tg[np.isnan(tg)] = np.inf
            out["parts"][g] = tg.min(axis=1)
        return out

    def prop2(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's Proposition 2 (corrected sum) at x: (B, n) -> (B, K+1)."""
        p = self.prop2_data
        if p is None:
            raise ValueError("bound: this checkpoint stores no Proposition-2 constants")
        if self._full_tree is None:
            self._full_tree = cKDTree(p["data"])
        xn = x.detach().numpy()
        dist, idx = self._full_tree.query(xn, k=1)
        xd = p["data"][np.asarray(idx, dtype=np.int64)]
        norms = p["norms"]
        resid = p["eps_max"] * np.concatenate([[0.0], np.cumsum(norms[:-1])])
        flow = np.abs(xn - xd) @ p["gains_full"].T + p["jump"]
        return torch.from_numpy(norms[None] * p["L"] * np.asarray(dist)[:, None] + resid[None] + flow)

    # ---- storage ---------------------------------------------------------------------------------------
    def state(self) -> dict:
        def t(a: np.ndarray) -> torch.Tensor:  # a copy: torch.save of a view would store its whole base array
            return torch.from_numpy(np.array(a, copy=True))

        out = {"components": list(self.components), "symmetry": self.symmetry.config(),
               "anchors": t(self.anchors), "rel_future": t(self.rel_future), "gains": t(self.gains),
               "jump": t(self.jump), "gains_certified": self.gains_certified, "n_candidates": self.n_candidates,
               "ood_distance": self.ood_distance}
        if self.prop2_data is not None:
            out["prop2"] = {k: (t(v) if isinstance(v, np.ndarray) else v) for k, v in self.prop2_data.items()}
        if self.groups:
            out["groups"] = {g: list(v) for g, v in self.groups.items()}
        if self.first_order is not None:
            out["first_order"] = {k: t(v) for k, v in self.first_order.items()}
        return out


def _np(a) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().numpy().astype(np.float64, copy=False)
    return np.asarray(a, dtype=np.float64)
