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

Certificate kind (`kcbf.bounds.kinds`). `gains_kind` says how G was obtained: "certified" (a proof: the
policy's `flow_gain`, or kcbf's piecewise-affine certifier `kcbf.bounds.pwa`), "pac" (the scenario approach,
`kcbf.bounds.pac`) or "estimated" (`estimate_flow_gain`); `kind` is the bound's, the weakest of its parts
(a first-order term's remainder constant is estimated, so such a bound is "estimated"); `assumptions` states
the model, region and inner step (for pac also eps, beta, the sample count and distribution) it holds under.
`region_box` (optional): the box of states (some coordinates, the rest free) outside which the bound is +inf
whatever the policy's region says, e.g. the box a pac statement or a piecewise-affine certificate covers.

Groups (optional, `groups`): the same minimum with the model terms restricted to a subset of the components
(e.g. z alone and x, y alone), each also capped by the whole-output bound; `evaluate` then returns them in
info["parts"]. A group of one component c also gets its two one-sided bounds, "<name>_below" and
"<name>_above": how far the true x_k,c can lie below / above x_hat_k,c. The model term is exact and signed,
d = (g Phi_k(x_d) - x_hat_k(x))_c, and the flow term F bounds the norm of Phi_k(x) - g Phi_k(x_d) over all the
components, so |(Phi_k(x) - g Phi_k(x_d))_c| <= F and

    x_hat_k,c - x_k,c <= F - d,        x_k,c - x_hat_k,c <= F + d

(the same with the first-order candidates' d and remainder), the minimum over the candidates, clipped to
[0, the two-sided part]. Where the model's error has a sign (the landing's model underestimates the ground
effect's lift: the true z lies above the prediction by up to 7 cm at k = 100 near the pad), only the side that
matters for a barrier pays for it.

`prop2` evaluates the paper's bound with the corrected residual sum, for comparison:
    ||C_h A^k|| L mu + eps_max sum_{i=0}^{k-1} ||C_h A^i|| + sum_j G_kj |x_j - x_d,j|,
with mu the full-state distance to the nearest data point, L a certified Lipschitz constant of phi on the
data box and eps_max the largest *lifted* one-step residual on the data.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from kcbf import _jit
from kcbf._arrays import all_finite, as_index
from kcbf.bounds import kernels
from kcbf.bounds.kinds import BOUND_KINDS, legacy_kind, strongest, weakest

if TYPE_CHECKING:
    from kcbf.systems.symmetry import Symmetry


class ErrorBound:
    """Online evaluation of the bound from stored constants (float64; numpy inside, for speed).

    Args:
        components: output coordinates bounded (e.g. (0, 1) = position).
        symmetry: a `kcbf.systems.symmetry.Symmetry`.
        anchors: (N, n) data states with a recorded K-step future.
        rel_future: (N, K+1, p) that future in each anchor's own frame (`symmetry.relative`).
        gains: (K+1, c) flow gains for `symmetry.distance_coords`.
        jump: (K+1,) the discontinuity term of the flow (e.g. a stop rule's).
        gains_certified: whether gains are certificates (policy) or estimates.
        region_fn: callable torch (B, n) -> (B,) bool, states where the gains hold.
        n_candidates: anchors tried per query.
        ood_distance: weighted distance (metres of bound at k = K) above which a state is flagged as far
            from the data.
        prop2: optional dict with norms (K+1,), L, eps_max, data (M, n), gains_full (K+1, n), jump.
        first_order: optional dict with index (N1,) anchors that have sensitivities, S (N1, K+1, p, c)
            (float32), M (K+1,) remainder constants, weights (c,) of the remainder's distance.
        groups: optional {name: indices into components} bounded separately (info["parts"]); a group of one
            component also gives "<name>_below" and "<name>_above" (module docstring).
        kind: how the gains were obtained, one of BOUND_KINDS (None: "certified" if gains_certified else
            "estimated", as checkpoints written before kinds were recorded).
        assumptions: plain values stating what the gains hold under (model, region, ts, ...; pac: eps, beta,
            n_samples, distribution), stored in the checkpoint.
        region_box: optional (lo (n,), hi (n,)) with -inf / +inf for free coordinates: the bound is +inf at
            states outside it (info["in_region"] False).
        search_weights: optional (c,) weights of the nearest-anchor search (default: the k = K gains); a pac
            bound keeps the weights its samples were scored with (`kcbf.bounds.pac`).
        pac_box: optional (lo, hi), finite, each (n,) for one box or (m, n) for m boxes: the boxes a PAC
            check of the whole bound sampled (`kcbf.bounds.pac_check`, its record in
            assumptions["pac_check"]); `kinds_np` says "pac" inside any of them.

    Raises:
        ValueError: n_candidates < 1, inconsistent first-order constants.
    """

    def __init__(
        self,
        components: Sequence[int],
        symmetry: Symmetry,
        anchors: ArrayLike | torch.Tensor,
        rel_future: ArrayLike | torch.Tensor,
        gains: ArrayLike | torch.Tensor,
        jump: ArrayLike | torch.Tensor,
        gains_certified: bool,
        region_fn: Callable[[torch.Tensor], torch.Tensor],
        n_candidates: int = 8,
        ood_distance: float = math.inf,
        prop2: dict | None = None,
        first_order: dict | None = None,
        groups: dict | None = None,
        kind: str | None = None,
        assumptions: dict | None = None,
        region_box: tuple | None = None,
        search_weights: ArrayLike | None = None,
        pac_box: tuple | None = None,
    ):
        self.components = tuple(int(c) for c in components)
        self.symmetry = symmetry
        self.anchors = _np(anchors)
        self.rel_future = _np(rel_future)
        self.gains = _np(gains)
        self.jump = _np(jump)
        gk = legacy_kind(bool(gains_certified)) if kind is None else kind
        if gk not in BOUND_KINDS:
            raise ValueError(f"bound.kind: must be one of {', '.join(BOUND_KINDS)}, got {gk!r}")
        if kind is not None and bool(gains_certified) != (gk == "certified"):
            raise ValueError(f"bound.gains_certified: {bool(gains_certified)} contradicts bound.kind={gk!r}")
        self.gains_kind = gk
        self.gains_certified = gk == "certified"
        self.kind = gk if first_order is None else weakest(gk, "estimated")
        self.assumptions = dict(assumptions or {})
        self.region_fn = region_fn
        self.K = self.rel_future.shape[1] - 1
        self.n_candidates = int(min(n_candidates, self.anchors.shape[0]))
        if self.n_candidates < 1:
            raise ValueError("bound.n_candidates: must be >= 1")
        self.ood_distance = float(ood_distance)
        self.prop2_data = (
            None
            if prop2 is None
            else {k: (_np(v) if isinstance(v, torch.Tensor) else v) for k, v in prop2.items()}
        )
        self.dcoords = list(symmetry.distance_coords)
        self.periods = np.asarray(symmetry.periods, dtype=np.float64)
        self._periodic = self.periods > 0
        self._any_periodic = bool(self._periodic.any())
        self._comp = as_index(self.components)
        self._anchor_d = np.ascontiguousarray(self.anchors[:, self.dcoords])  # (N, c)
        self._dcols = as_index(self.dcoords)
        w = self.gains[-1].copy() if self.dcoords else np.zeros(0)
        w[~(w > 0)] = 1e-12
        self.weights = w
        self.search_weights = None if search_weights is None else _np(search_weights).copy()
        if self.search_weights is not None:
            if self.search_weights.shape != w.shape:
                raise ValueError(f"bound.search_weights: expected {w.shape[0]} values (distance "
                                 f"coordinates), got shape {self.search_weights.shape}")
            self.search_weights[~(self.search_weights > 0)] = 1e-12
        self._search_w = w if self.search_weights is None else self.search_weights
        self.region_box = None
        self._box = None
        if region_box is not None:
            lo, hi = (_np(a).reshape(-1) for a in region_box)
            n = self.anchors.shape[1]
            if lo.shape != (n,) or hi.shape != (n,) or not (lo <= hi).all():  # NaN fails too
                raise ValueError(f"bound.region_box: expected lo <= hi, (n = {n},) each, without NaN")
            self.region_box = (lo, hi)
            cols = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
            self._box = (cols, lo[cols], hi[cols]) if cols.size else None
        self.pac_box = None
        if pac_box is not None:
            lo, hi = (_np(a) for a in pac_box)
            n = self.anchors.shape[1]
            if (lo.shape != hi.shape or lo.ndim not in (1, 2) or lo.shape[-1] != n or not lo.size
                    or not (np.isfinite(lo).all() and np.isfinite(hi).all()) or not (lo <= hi).all()):
                raise ValueError(f"bound.pac_box: expected finite lo <= hi, (n = {n},) or (m, n) each")
            if not isinstance(self.assumptions.get("pac_check"), dict):
                raise ValueError("bound.pac_box: needs the check's record in assumptions['pac_check']")
            self.pac_box = (lo, hi)
        # periodic coordinates of the box (one period from lo at most): a state is inside modulo the period
        rec = self.assumptions.get("pac_check") if self.pac_box is not None else None
        self._pac_periods = {int(j): float(P) for j, P in (rec or {}).get("periods", {}).items()}
        # the strongest kind the bound gives at some state: "pac" inside a checked box when that is stronger
        self.best_kind = self.kind if self.pac_box is None else strongest(self.kind, "pac")
        self._tree = cKDTree(self._embed(self.anchors)) if self.dcoords else None
        # one non-periodic distance coordinate (e.g. the Dubins speed under SE(2)): single queries on a line
        line = self._tree is not None and self._tree.m == 1 and bool(np.isfinite(self._tree.data).all())
        self._line = _LineIndex(self._tree.data[:, 0]) if line else None
        self._full_tree = None
        # output groups bounded separately (indices into `components`), e.g. {"xy": [0, 1], "z": [2]}
        self.groups = {str(g): [int(i) for i in v] for g, v in (groups or {}).items()}
        for g, cols in self.groups.items():
            if not cols or not all(0 <= i < len(self.components) for i in cols):
                raise ValueError(f"bound.groups.{g}: {cols} must be indices into the bounded components "
                                 f"{list(self.components)} (0..{len(self.components) - 1}), at least one")
        # the one-sided parts of the one-component groups: {group: (component column, below name, above name)}
        self._sided = {g: (cols[0], f"{g}_below", f"{g}_above") for g, cols in self.groups.items()
                       if len(cols) == 1}
        taken = sorted(set(self.groups) & set(self.part_names()[len(self.groups):]))
        if taken:
            raise ValueError(f"bound.groups: {taken[0]!r} is the name of a one-sided part of another group "
                             f"(a group of one component gets <name>_below and <name>_above); rename it")
        self.first_order = None
        if first_order is not None:
            fo = {
                k: (
                    _np(v)
                    if k != "S"
                    else np.asarray(v.numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float32)
                )
                for k, v in first_order.items()
            }
            fo["index"] = fo["index"].astype(np.int64)
            if fo["S"].shape != (fo["index"].size, self.K + 1, len(self.components), len(self.dcoords)):
                raise ValueError(
                    f"bound.first_order: sensitivities of shape {fo['S'].shape} do not match "
                    f"{fo['index'].size} anchors x {self.K + 1} steps x {len(self.components)} x "
                    f"{len(self.dcoords)}"
                )
            self.first_order = fo
            self._fo_tree = cKDTree(self._embed(self.anchors[fo["index"]]))

    # ---- nearest-anchor search -------------------------------------------------------------------------
    def _embed(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B, e) search coordinates: w_j x_j for each distance coordinate, and for a periodic one
        the point (R cos a, R sin a), a = 2 pi x_j / P_j, on a circle of radius R = w_j P_j / (2 pi)."""
        if not self._any_periodic:
            return x[:, self.dcoords] * self._search_w
        cols = []
        for j, c in enumerate(self.dcoords):
            w, P = self._search_w[j], self.periods[j]
            if P > 0:
                ang = 2 * math.pi * x[:, c] / P
                R = w * P / (2 * math.pi)
                cols += [R * np.cos(ang), R * np.sin(ang)]
            else:
                cols.append(w * x[:, c])
        return np.stack(cols, axis=1)

    def _candidates(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B, C) indices of the C nearest anchors in the search coordinates, nearest first."""
        if self._tree is None:
            return np.zeros((x.shape[0], 1), dtype=np.int64)
        if self._line is not None and x.shape[0] == 1:  # same answer as the tree, without its call overhead
            idx = self._line.query(float(x[0, self.dcoords[0]] * self._search_w[0]), self.n_candidates)
            if idx is not None:
                return idx
        _, idx = self._tree.query(self._embed(x), k=self.n_candidates)
        idx = np.asarray(idx, dtype=np.int64).reshape(x.shape[0], -1)
        # the tree answers len(anchors) for neighbours it cannot reach (distances overflowing to inf)
        return np.where(idx < self.anchors.shape[0], idx, idx[:, :1] % self.anchors.shape[0])

    def _coord_delta(self, x: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Signed x_j - xa_j over the distance coords, periodic ones wrapped to about [-P/2, P/2], for the
        anchors idx: x (B, n), idx (B, C) -> (B, C, c)."""
        d = x[:, self._dcols][:, None] - self._anchor_d.take(idx, axis=0)
        if self._any_periodic:
            P = self.periods
            Ps = np.where(P > 0, P, 1.0)
            d = np.where(self._periodic, d - Ps * np.floor(d / Ps + 0.5), d)
        return d

    # ---- the bound -------------------------------------------------------------------------------------
    def evaluate(self, x: torch.Tensor, xs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The bound on ||x_k - xs[:, k]|| over the components, for every k.

        Args:
            x: (B, n) states.
            xs: (B, K+1, n) the model's predictions from them.

        Returns:
            The bound (B, K+1) (+inf outside the certified region or for a non-finite prediction) and an info
            dict of tensors: mu (B,) weighted distance to the nearest anchor (metres of bound at k = K),
            nearest (B,) its index, in_region (B,), far_from_data (B,) mu > ood_distance, and parts {group:
            (B, K+1)} with groups.
        """
        e, info = self.evaluate_np(x.detach().numpy(), xs.detach().numpy(), self.region_fn(x).numpy())
        return torch.from_numpy(e), as_tensors(info)

    def evaluate_np(self, x: np.ndarray, xs: np.ndarray, in_region: np.ndarray) -> tuple[np.ndarray, dict]:
        """The numpy version of `evaluate` (the filter's per-step path).

        States outside the certified region (and outside `region_box`), or whose prediction is not finite,
        get +inf (never NaN) without touching the anchor index.

        Args:
            x: (B, n) float64 states.
            xs: (B, K+1, n) the model's predictions.
            in_region: (B,) bool, the backup's certified region at x.

        Returns:
            The bound (B, K+1) and the info dict of `evaluate`, numpy arrays.
        """
        if self._box is not None:
            in_region = in_region & self.in_box(x)
        if x.shape[0] == 1 and not self.groups and self.first_order is None:
            one = self._evaluate_one(x, xs, in_region)
            if one is not None:
                return one
        xs_c = xs[:, :, self._comp]  # (B, K+1, p)
        if not (in_region.all() and np.isfinite(xs_c).all() and np.isfinite(x).all()):
            return self._evaluate_partly(x, xs, in_region)
        idx = self._candidates(x)  # (B, C)
        carried = self.symmetry.apply(x, self.rel_future.take(idx, axis=0))  # (B, C, K+1, p)
        diff = carried - xs_c[:, None]
        total, flow0, dist = self._totals(diff, x, idx)  # (B, C, K+1) each, dist (B, C, c)
        e = np.minimum.reduce(total, axis=1)
        mu = np.minimum.reduce(dist @ self.weights, axis=1) if self.dcoords else np.zeros(x.shape[0])
        info = {
            "mu": mu,
            "nearest": idx[:, 0],
            "in_region": in_region,
            "far_from_data": mu > self.ood_distance,
        }
        fo = self._first_order_terms(x, xs) if self.first_order is not None else None
        if fo is not None:
            e = np.minimum(e, fo["total"])
        if self.groups:
            parts = {}
            for g, cols in self.groups.items():
                eg = _min_candidates(_norm(diff[..., cols]) + flow0)
                if fo is not None:
                    eg = np.minimum(eg, fo["parts"][g])
                parts[g] = np.minimum(eg, e)  # a bound on the whole output bounds every part
            for g, (c, below, above) in self._sided.items():  # signed model term (module docstring)
                d = diff[..., c]  # (B, C, K+1) g Phi_k(x_a) - x_hat_k, exact
                lo, hi = _min_candidates(flow0 - d), _min_candidates(flow0 + d)
                if fo is not None:
                    lo, hi = np.minimum(lo, fo["parts"][below]), np.minimum(hi, fo["parts"][above])
                parts[below] = np.clip(lo, 0.0, parts[g])
                parts[above] = np.clip(hi, 0.0, parts[g])
            info["parts"] = parts
        return e, info

    def part_names(self) -> list[str]:
        """The keys of info["parts"]: the groups, then the one-sided parts of one-component groups."""
        return [*self.groups, *(n for _, lo, hi in self._sided.values() for n in (lo, hi))]

    def _evaluate_one(self, x: np.ndarray, xs: np.ndarray, in_region: np.ndarray):
        """`evaluate_np` for one state (the filter's step) in fewer numpy calls.

        The same candidates and the same formulas (NaN counted as +inf by fmin); None when the state is
        outside the region or anything is not finite (the general path then answers).

        Args:
            x: (1, n) float64 state.
            xs: (1, K+1, n) the model's prediction.
            in_region: (1,) bool, already intersected with `region_box`.

        Returns:
            (e (1, K+1), info) as `evaluate_np`, or None.
        """
        if not in_region[0]:
            return None
        if _jit.enabled():
            one = self.evaluate_one(x[0], xs[0])
            if one is not None:
                e, mu, nearest = one
                info = {"mu": np.array([mu]), "nearest": np.array([nearest]), "in_region": in_region,
                        "far_from_data": np.array([mu > self.ood_distance])}
                return e[None], info
        xs_c = xs[0][:, self._comp]  # (K+1, p)
        if not all_finite(xs_c, x):
            return None
        idx = self._candidates(x)  # (1, C)
        diff = self.symmetry.apply(x, self.rel_future.take(idx, axis=0))[0]  # (C, K+1, p)
        diff -= xs_c
        dist = np.abs(self._coord_delta(x, idx)[0])  # (C, c)
        flow = dist @ self.gains.T  # (C, K+1)
        flow += self.jump
        total = np.hypot(diff[..., 0], diff[..., 1]) if diff.shape[-1] == 2 else _norm(diff)
        total += flow
        e = np.fmin.reduce(total, axis=0)  # NaN candidates ignored, as +inf
        if math.isnan(e @ e):  # a NaN at every candidate somewhere (e >= 0: e . e is NaN only then)
            e[np.isnan(e)] = np.inf
        mu = min((dist @ self.weights).tolist()) if self.dcoords else 0.0  # finite distances: no NaN
        info = {"mu": np.array([mu]), "nearest": idx[:, 0], "in_region": in_region,
                "far_from_data": np.array([mu > self.ood_distance])}
        return e[None], info

    def evaluate_one(self, x: np.ndarray, xs: np.ndarray) -> tuple[np.ndarray, float, int] | None:
        """The bound at one state inside its region, by the compiled kernel (`kcbf.bounds.kernels`): what the
        filter's step needs, as plain numbers.

        Args:
            x: (n,) float64 state (inside the certified region and `region_box`: the caller tested).
            xs: (K+1, n) its prediction.

        Returns:
            (e (K+1,), mu, index of the nearest candidate anchor), or None when the kernel cannot answer
            (kernels off, a symmetry without `kernel_spec`, output groups or first-order terms, a
            non-finite state or prediction): `evaluate_np` answers then.
        """
        plan = self.__dict__.get("_plan")
        if plan is None:
            plan = self._kernel_plan()
        if not plan or not _jit.enabled():
            return None
        xs_c = xs[:, self._comp]  # (K+1, p), a view for consecutive components
        e = np.empty(self.K + 1)
        idx = np.empty(self.n_candidates, dtype=np.int64)
        mu = -2.0
        line = self._line
        if line is not None:  # the line search and the bound in one call
            mu = kernels.bound_one_line(x, xs_c, line._sorted, line._order, plan[0], plan[1], idx, *plan[2:],
                                        e)
        if mu == -2.0:  # no line index, or a tie on it: the tree's candidates
            if not math.isfinite(sum(x.tolist())):
                return None
            idx = self._candidates(x[None])[0]
            mu = kernels.bound_one(x, xs_c, idx, *plan[2:], e)
        if mu < 0:  # a non-finite state or prediction: the general path answers
            return None
        return e, mu, int(idx[0])

    # what `_kernel_plan` is made of: assigning any of these drops the plan (`__setattr__`)
    _PLAN_FIELDS = frozenset({"rel_future", "_anchor_d", "gains", "jump", "weights", "symmetry", "dcoords",
                              "periods", "groups", "first_order", "_search_w", "_line", "_comp"})

    def __setattr__(self, name, value):
        if name in ErrorBound._PLAN_FIELDS:
            self.__dict__.pop("_plan", None)
        object.__setattr__(self, name, value)

    def _kernel_plan(self) -> tuple:
        """The arguments `kcbf.bounds.kernels.bound_one_line` takes besides (x, xs_c, the line's arrays, idx,
        e): the line's coordinate and weight, then what `bound_one` takes after (x, xs_c, idx): the bound's
        own arrays (so that changing them in place is what the kernel sees; assigning new ones drops the
        plan, `__setattr__`), the symmetry's spec and scratch. () when the kernel does not apply (a symmetry
        without `kernel_spec`, output groups, first-order terms): the numpy path answers."""
        spec = self.symmetry.kernel_spec()
        plan: tuple = ()
        if spec is not None and not self.groups and self.first_order is None:
            line = (int(self.dcoords[0]), float(self._search_w[0])) if self._line is not None else (0, 0.0)
            plan = (*line, self.rel_future, self._anchor_d, np.array(self.dcoords, dtype=np.int64),
                    self.periods, self.gains, self.jump, self.weights, *spec, np.empty(len(self.components)),
                    np.empty(len(self.dcoords)))
        self.__dict__["_plan"] = plan
        return plan

    def kinds_np(self, x: np.ndarray) -> list[str]:
        """(B, n) -> the kind of certificate the bound gives at each state: "pac" inside a box of `pac_box`
        (where a PAC check of the whole bound sampled, when that is stronger than the bound's own kind),
        else `kind`."""
        if self.best_kind == self.kind:
            return [self.kind] * x.shape[0]
        lo, hi = (np.atleast_2d(a) for a in self.pac_box)  # (m, n): one row per checked box
        x = np.asarray(x, dtype=np.float64)[:, None, :]  # (B, 1, n)
        if self._pac_periods:  # inside modulo the period, measured from each box's own lower end
            x = np.repeat(x, lo.shape[0], axis=1)
            for j, P in self._pac_periods.items():
                x[:, :, j] = lo[:, j] + np.mod(x[:, :, j] - lo[:, j], P)
        inside = ((x >= lo) & (x <= hi)).all(axis=2).any(axis=1)  # NaN is outside
        return [self.best_kind if i else self.kind for i in inside.tolist()]

    def in_box(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B,) bool: inside `region_box` (all True without one; NaN is outside)."""
        if self._box is None:
            return np.ones(x.shape[0], dtype=bool)
        cols, lo, hi = self._box
        xc = x[:, cols]
        return ((xc >= lo) & (xc <= hi)).all(axis=1)

    def candidate_flow_terms(self, x: np.ndarray, future: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What the flow term of every candidate anchor must cover at x, given x's TRUE future.

        Args:
            x: (B, n) states; future: (B, K+1, p) their true futures on the bounded components.

        Returns:
            residual (B, C, K+1) = ||Phi_k(x) - g Phi_k(x_a)|| for the C candidate anchors x_a that `evaluate`
            uses at x (nearest first), and dist (B, C, c) = |x_j - x_a,j| over the distance coordinates
            (periodic ones wrapped): the bound at x is valid whenever residual <= dist @ gains.T + jump.
        """
        idx = self._candidates(x)
        carried = self.symmetry.apply(x, self.rel_future.take(idx, axis=0))  # (B, C, K+1, p)
        return _norm(future[:, None] - carried), np.abs(self._coord_delta(x, idx))

    def _totals(self, diff: np.ndarray, x: np.ndarray, idx: np.ndarray):
        """Candidate bounds ||diff|| + sum_j G_kj |x_j - xa_j| + jump_k with NaN -> +inf: diff (B, C, K+1, p),
        x (B, n), idx (B, C) -> total and the flow term (B, C, K+1), the distances (B, C, c)."""
        dist = np.abs(self._coord_delta(x, idx))
        flow0 = dist @ self.gains.T
        flow0 += self.jump
        total = _norm(diff)
        total += flow0
        total[np.isnan(total)] = np.inf
        return total, flow0, dist

    def _evaluate_partly(self, x: np.ndarray, xs: np.ndarray, in_region: np.ndarray):
        """`evaluate_np` when some states are outside the region or have a non-finite prediction: +inf there
        (mu too, nearest -1), the others evaluated."""
        B = x.shape[0]
        ok = in_region & np.isfinite(xs[:, :, self._comp]).all(axis=(1, 2)) & np.isfinite(x).all(axis=1)
        e = np.full((B, self.K + 1), np.inf)
        mu = np.full(B, np.inf)
        nearest = np.full(B, -1, dtype=np.int64)
        parts = {g: np.full((B, self.K + 1), np.inf) for g in self.part_names()}
        if ok.any():
            e_ok, info_ok = self.evaluate_np(x[ok], xs[ok], in_region[ok])
            e[ok], mu[ok], nearest[ok] = e_ok, info_ok["mu"], info_ok["nearest"]
            for g in parts:
                parts[g][ok] = info_ok["parts"][g]
        info = {"mu": mu, "nearest": nearest, "in_region": in_region, "far_from_data": mu > self.ood_distance}
        if self.groups:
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
        delta = self._coord_delta(x, idx)  # (B, C1, c), signed
        carried = self.symmetry.apply(x, self.rel_future.take(idx, axis=0))  # (B, C1, K+1, p)
        lin = np.einsum("bckpq,bcq->bckp", fo["S"][j].astype(np.float64), delta)  # S_a,k delta
        diff = carried + lin - xs[:, None, :, self._comp]
        dw = np.abs(delta) @ fo["weights"]  # (B, C1) metres
        rem = 0.5 * fo["M"][None, None, :] * (dw**2)[:, :, None]  # (B, C1, K+1)
        out = {"total": _min_candidates(_norm(diff) + rem), "parts": {}}
        for g, cols in self.groups.items():
            out["parts"][g] = _min_candidates(_norm(diff[..., cols]) + rem)
        for c, below, above in self._sided.values():  # signed linear part, remainder both ways
            out["parts"][below] = _min_candidates(rem - diff[..., c])
            out["parts"][above] = _min_candidates(rem + diff[..., c])
        return out

    def prop2(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's Proposition 2 (corrected sum), for comparison.

        Args:
            x: (B, n) states.

        Returns:
            (B, K+1) the Proposition-2 bound.

        Raises:
            ValueError: the bound stores no Proposition-2 constants (`bound.prop2: false`).
        """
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
        """The constants as plain values and tensors (a checkpoint's `bound` entry)."""

        def t(a: np.ndarray) -> torch.Tensor:  # a copy: torch.save of a view would store its whole base array
            return torch.from_numpy(np.array(a, copy=True))

        out = {
            "components": list(self.components),
            "symmetry": self.symmetry.config(),
            "anchors": t(self.anchors),
            "rel_future": t(self.rel_future),
            "gains": t(self.gains),
            "jump": t(self.jump),
            "gains_certified": self.gains_certified,
            "kind": self.kind,
            "gains_kind": self.gains_kind,
            "assumptions": dict(self.assumptions),
            "n_candidates": self.n_candidates,
            "ood_distance": self.ood_distance,
        }
        if self.region_box is not None:
            out["region_box"] = t(np.stack(self.region_box))
        if self.search_weights is not None:
            out["search_weights"] = t(self.search_weights)
        if self.pac_box is not None:
            out["pac_box"] = t(np.stack(self.pac_box))
        if self.prop2_data is not None:
            out["prop2"] = {k: (t(v) if isinstance(v, np.ndarray) else v) for k, v in self.prop2_data.items()}
        if self.groups:
            out["groups"] = {g: list(v) for g, v in self.groups.items()}
        if self.first_order is not None:
            out["first_order"] = {k: t(v) for k, v in self.first_order.items()}
        return out


def as_tensors(info: dict) -> dict:
    """The bound's info dict with its numpy arrays (nested dicts too, e.g. "parts") as tensors."""
    return {
        k: as_tensors(v) if isinstance(v, dict) else torch.from_numpy(np.asarray(v)) for k, v in info.items()
    }


def _norm(d: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: (..., p) -> (...)."""
    return np.sqrt(np.einsum("...p,...p->...", d, d))


def _min_candidates(total: np.ndarray) -> np.ndarray:
    """Minimum over the candidate axis with NaN counted as +inf: (B, C, K+1) -> (B, K+1)."""
    total[np.isnan(total)] = np.inf
    return total.min(axis=1)


class _LineIndex:
    """The k nearest neighbours of one query among finite points on a line, exactly as a kd-tree answers
    them, or None when ties make that answer depend on the tree's search order (then ask the tree).

    The k nearest are unique when the k-th and (k+1)-th smallest squared distances differ, and the first is
    unique when the two smallest differ; the order of the others does not matter (the bound is a minimum)."""

    def __init__(self, values: np.ndarray):
        self._order = np.argsort(values, kind="stable")
        self._sorted = values[self._order]
        self._sorted_list = self._sorted.tolist()  # Python floats: bisect and slices without numpy calls

    def query(self, q: float, k: int) -> np.ndarray | None:
        """q: the query point; 1 <= k <= number of points -> (1, k) int64 indices, nearest first, or None."""
        if not math.isfinite(q):
            return None
        i = bisect.bisect_left(self._sorted_list, q)  # = searchsorted(q) (side="left"), the values finite
        lo = max(0, i - k - 1)  # the k + 1 nearest lie in [i - k - 1, i + k + 1)
        d2 = [
            (a - q) * (a - q) for a in self._sorted_list[lo : i + k + 1]
        ]  # squared, as the tree compares
        rank = sorted(range(len(d2)), key=d2.__getitem__)
        if len(rank) > k and d2[rank[k - 1]] == d2[rank[k]]:
            return None
        if k > 1 and d2[rank[0]] == d2[rank[1]]:
            return None
        return self._order[lo : lo + len(d2)].take(rank[:k])[None]


def _np(a) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().numpy().astype(np.float64, copy=False)
    return np.asarray(a, dtype=np.float64)
