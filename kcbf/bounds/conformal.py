"""`ConformalMargin`: a calibrated, statistical alternative to the worst-case error bound.

Where the sound bound of `kcbf.bounds.error_bound` stays too conservative (the quadrotor's last centimetre,
SPEC §1.4), the filter can use margins calibrated on held-out backup trajectories instead. They carry a
*statistical* guarantee on the data distribution, not a certificate, and are named so everywhere (checkpoint
`margin.kind = "split-conformal"`, metrics `certificate = "statistical"`).

Construction (split conformal, Mondrian over regions, coverage jointly over k and over output groups):

1. Regions partition the state space (boxes on chosen coordinates, first match wins, the last region may be
   the rest); every calibration trajectory contributes at most ONE window per region, drawn at random among
   its windows that start in the region, so windows are i.i.d. across trajectories (exchangeable).
2. Each region's windows are split in two. On the first part the normaliser sigma[g, k] is the
   `norm_quantile` of the k-step error of group g (e.g. xy or z position error), floored.
3. On the second part (n windows) the score of a window is s = max over g, k of err[g, k] / sigma[g, k]; q is
   the ceil((n + 1) level)-th smallest score (+inf when n is too small for the level: a finite q needs
   n >= level / (1 - level) windows in the region, `min_calibration_windows`; 19 at 95%, 999 at 99.9%).
4. The margin of a state in that region is q sigma[g, k].

For a new window drawn like the calibration windows of its region, P(err[g, k] <= margin[g, k] for every g
and every k = 0..K) >= level (the split-conformal guarantee; per-k margins would only cover each k on its
own, which falls short jointly: docs/landing.md). States outside every region get +inf.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike

log = logging.getLogger(__name__)


def min_calibration_windows(level: float) -> int:
    """The fewest quantile-half windows n of a region for which ceil((n + 1) level) <= n, i.e. a finite q at
    `level` (19 at 0.95, 99 at 0.99, 999 at 0.999). A region has about half its calibration windows there."""
    if not 0 < level < 1:
        raise ValueError(f"margin.level: must be in (0, 1), got {level}")
    n = max(1, math.floor(level / (1 - level)) - 1)
    while math.ceil((n + 1) * level) > n:
        n += 1
    return n


def conformal_rank_quantile(scores: np.ndarray, level: float) -> float:
    """The ceil((n + 1) level)-th smallest of n scores: +inf when that rank exceeds n (too few scores for the
    level), 0 when level <= 0 (the rank is < 1)."""
    n = scores.size
    rank = math.ceil((n + 1) * level)
    if rank > n:
        return math.inf
    if rank < 1:
        return 0.0
    return float(np.partition(scores, rank - 1)[rank - 1])


class ConformalMargin:
    """Calibrated margins (B, K+1, G) for output groups.

    Args:
        groups: {name: components} or {name: {"components": [...], "side": "both" | "below" | "above"}}, e.g.
            {"xy": (0, 1), "z_below": {"components": [2], "side": "below"}}. "both" bounds the error norm
            ||x_k - x_hat_k|| over the components; "below" (one component) bounds how far the truth can lie
            below the prediction, max(x_hat_k - x_k, 0); "above" the other way.
        regions: list of {"name": str, "box": {coord: [lo, hi]}} (an empty box matches every state).
        sigma: (R, G, K+1) normalisers.
        q: (R,) conformal quantiles.
        n_cal: (R,) calibration windows used.
        level: target joint coverage.
        local: None, or the local difficulty model of `calibrate_conformal` (kind "knn" or "ridge").
        support: None, or (2, n) [lo; hi]: margins are +inf outside this box.
        scores: None, or per region the (n_cal,) conformity scores q was taken from (normalised by the local
            difficulty): what `quantile_at` re-ranks at another level (adaptive conformal,
            `kcbf.bounds.adaptive`).

    Raises:
        ValueError: a group side other than both, below or above (or one-sided over several components).
    """

    kind = "split-conformal"

    def __init__(
        self,
        groups: dict,
        regions: list,
        sigma: ArrayLike,
        q: ArrayLike,
        n_cal: ArrayLike,
        level: float,
        local: dict | None = None,
        support: ArrayLike | None = None,
        scores: Sequence[ArrayLike] | None = None,
    ):
        self.groups, self.sides = {}, {}
        for k, v in groups.items():
            spec = dict(v) if isinstance(v, dict) else {"components": v, "side": "both"}
            side = str(spec.get("side", "both"))
            comps = tuple(int(c) for c in spec["components"])
            if side not in ("both", "below", "above") or (side != "both" and len(comps) != 1):
                raise ValueError(
                    f"margin.groups.{k}: side must be both, below or above (one component), got "
                    f"{side!r} with {list(comps)}"
                )
            self.groups[str(k)], self.sides[str(k)] = comps, side
        self.group_names = list(self.groups)
        self.regions = [
            {
                "name": str(r["name"]),
                "box": {int(c): (float(b[0]), float(b[1])) for c, b in r.get("box", {}).items()},
            }
            for r in regions
        ]
        self.sigma = np.asarray(sigma, dtype=np.float64)
        self.q = np.asarray(q, dtype=np.float64)
        self.n_cal = np.asarray(n_cal, dtype=np.int64)
        self.level = float(level)
        R, G = len(self.regions), len(self.groups)
        if self.sigma.shape[:2] != (R, G) or self.q.shape != (R,):
            raise ValueError(
                f"margin: sigma {self.sigma.shape} / q {self.q.shape} do not match {R} regions x {G} groups"
            )
        self.K = self.sigma.shape[2] - 1
        # the box of the calibration starts: the margins say nothing outside it (+inf there)
        self.support = None if support is None else np.asarray(support, dtype=np.float64).reshape(2, -1)
        self.scores = None if scores is None else [np.sort(np.asarray(a, dtype=np.float64)) for a in scores]
        if self.scores is not None and len(self.scores) != R:
            raise ValueError(f"margin: {len(self.scores)} score arrays for {R} regions")
        self.margins = self.q[:, None, None] * self.sigma  # (R, G, K+1)
        self.margins[~np.isfinite(self.margins)] = np.inf
        # locally normalised margins: a difficulty d(x) from the k nearest fit-half windows of the region
        self.local = None
        if local is not None and local.get("kind", "knn") == "ridge":
            self.local = {
                "kind": "ridge",
                "mean": np.asarray(local["mean"], dtype=np.float64),
                "scale": np.asarray(local["scale"], dtype=np.float64),
                "weights": np.asarray(local["weights"], dtype=np.float64),  # (R, 1 + 2 c)
                "log_range": np.asarray(local["log_range"], dtype=np.float64),  # (R, 2)
                "coords": np.asarray(local["coords"], dtype=np.int64),  # (c,) the state coordinates used
            }
        elif local is not None:
            from scipy.spatial import cKDTree

            lc = {
                "kind": "knn",
                "scale": np.asarray(local["scale"], dtype=np.float64),
                "k": int(local["k"]),
                "floor": float(local["floor"]),
                "states": [np.asarray(a, dtype=np.float64) for a in local["states"]],
                "scores": [np.asarray(a, dtype=np.float64) for a in local["scores"]],
            }
            lc["trees"] = [cKDTree(a / lc["scale"]) if a.shape[0] else None for a in lc["states"]]
            self.local = lc

    def region_of(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B,) region index, -1 where no region matches or x lies outside the support box."""
        coords, lo, hi, free = self._region_boxes()
        xr = x[:, None, coords]
        inside = (((xr >= lo) & (xr <= hi)) | free).all(axis=2)  # (B, R); a region's free coordinates match
        out = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)  # the first match wins
        if self.support is not None:
            out[((x < self.support[0]) | (x > self.support[1])).any(axis=1)] = -1
        return out

    def _region_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The regions' boxes as arrays over the coordinates any region boxes, (c,): coords, then (R, c): lo,
        hi and whether the region leaves the coordinate free; cached."""
        cache = self.__dict__.get("_boxes")
        if cache is None:
            coords = sorted({c for reg in self.regions for c in reg["box"]})
            R, n = len(self.regions), len(coords)
            lo, hi, free = np.zeros((R, n)), np.zeros((R, n)), np.ones((R, n), dtype=bool)
            for r, reg in enumerate(self.regions):
                for c, (a, b) in reg["box"].items():
                    q = coords.index(c)
                    lo[r, q], hi[r, q], free[r, q] = a, b, False
            cache = self.__dict__["_boxes"] = (np.array(coords, dtype=np.int64), lo, hi, free)
        return cache

    def log_difficulty_and_grad(self, x: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ridge difficulty's logarithm and its gradient (how fast the margins change along a motion:
        d margin / dx = margin * grad log d).

        Args:
            x: (B, n) states.
            r: (B,) their region indices (`region_of`).

        Returns:
            log d(x) (B,) and its gradient (B, n).
        """
        lc = self.local
        return _ridge_log_difficulty(x, lc["weights"][r], lc["log_range"][r], lc["coords"], lc["mean"],
                                     lc["scale"])

    def difficulty(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The local difficulty d(x) that scales the margins.

        1 without local normalisation; "knn": mean fit-half score of the k nearest calibration starts of the
        region (scaled coordinates), at least `floor` (piecewise constant in x); "ridge": exp of a ridge fit
        of the log fit-half scores on [1, s, s^2] (smooth in x, `log_difficulty_and_grad`).

        Args:
            x: (B, n) states.
            r: (B,) their region indices (`region_of`).

        Returns:
            (B,) difficulties.
        """
        d = np.ones(x.shape[0])
        if self.local is None:
            return d
        lc = self.local
        if lc["kind"] == "ridge":
            logd, _ = _ridge_log_difficulty(x, lc["weights"][r], lc["log_range"][r], lc["coords"], lc["mean"],
                                            lc["scale"], with_grad=False)
            return np.exp(logd)
        for reg in np.unique(r[r >= 0]):
            tree = lc["trees"][reg]
            m = r == reg
            if tree is None:
                d[m] = np.inf
                continue
            kk = min(lc["k"], lc["states"][reg].shape[0])
            _, nb = tree.query(x[m] / lc["scale"], k=kk)
            nb = np.asarray(nb).reshape(int(m.sum()), -1)
            d[m] = np.maximum(lc["scores"][reg][nb].mean(axis=1), lc["floor"])
        return d

    def evaluate_np(self, x: np.ndarray) -> np.ndarray:
        """x (B, n) -> margins (B, K+1, G) (+inf outside every region)."""
        r = self.region_of(x)
        sel = np.flatnonzero(r >= 0)
        m = self.margins[r[sel]].transpose(0, 2, 1)  # (B', K+1, G)
        if self.local is not None and sel.size:
            m = m * self.difficulty(x[sel], r[sel])[:, None, None]
        if sel.size == x.shape[0]:
            return np.ascontiguousarray(m)
        out = np.full((x.shape[0], self.K + 1, len(self.groups)), np.inf)
        out[sel] = m
        return out

    def quantile_at(self, level: float) -> np.ndarray:
        """(R,) the conformal quantile of every region at another `level` (its stored scores re-ranked; +inf
        where a region has too few for it, 0 at level <= 0). ValueError without stored scores."""
        if self.scores is None:
            raise ValueError("margin: these margins keep no calibration scores (calibrated before they were "
                             "stored); recalibrate to use filter.adaptive")
        return np.array([conformal_rank_quantile(a, level) if a.size else math.inf for a in self.scores])

    def covered(self, pred: np.ndarray, true: np.ndarray, margins: np.ndarray) -> np.ndarray:
        """Whether the truth lies within the margins jointly over k and groups.

        Args:
            pred: (B, K+1, n) predictions.
            true: (B, K+1, n) true trajectories (NaN samples are not checked).
            margins: (B, K+1, G) margins (`evaluate_np`, or scaled ones).

        Returns:
            (B,) bool: err[g, k] <= margin[g, k] for every group g and every k.
        """
        ok = np.ones(pred.shape[0], dtype=bool)
        for i, (g, c) in enumerate(self.groups.items()):
            e = group_error(pred, true, c, self.sides[g])
            ok &= ~(e > margins[..., i]).any(axis=1)  # NaN errors (an ended truth) compare False
        return ok

    def group(self, name: str) -> int:
        """The index of output group `name` in the margins' last axis (KeyError for an unknown one)."""
        if name not in self.groups:
            raise KeyError(f"margin: no output group {name!r}; has {self.group_names}")
        return self.group_names.index(name)

    def summary(self) -> dict:
        """Level and, per region, calibration windows, q and the margins at k = 1, min(10, K), K (metrics)."""
        return {
            "kind": self.kind,
            "level": self.level,
            "regions": {
                reg["name"]: {
                    "n_calibration": int(self.n_cal[r]),
                    "q": float(self.q[r]),
                    **{
                        f"margin_{g}_k{k}_m": float(self.margins[r, i, k])
                        for i, g in enumerate(self.group_names)
                        for k in sorted({1, min(10, self.K), self.K})
                    },
                }
                for r, reg in enumerate(self.regions)
            },
        }

    def state(self) -> dict:
        """Plain values and tensors that `from_state` rebuilds the margins from (a checkpoint's entry)."""
        out_local = None
        if self.local is not None and self.local["kind"] == "ridge":
            out_local = {k: v if k == "kind" else torch.from_numpy(v) for k, v in self.local.items()}
        elif self.local is not None:
            lc = self.local
            out_local = {
                "kind": "knn",
                "scale": torch.from_numpy(lc["scale"]),
                "k": lc["k"],
                "floor": lc["floor"],
                "states": [torch.from_numpy(a) for a in lc["states"]],
                "scores": [torch.from_numpy(a) for a in lc["scores"]],
            }
        return {
            "kind": self.kind,
            "local": out_local,
            "groups": {k: {"components": list(v), "side": self.sides[k]} for k, v in self.groups.items()},
            "regions": [
                {"name": r["name"], "box": {str(c): list(b) for c, b in r["box"].items()}}
                for r in self.regions
            ],
            "sigma": torch.from_numpy(self.sigma),
            "q": torch.from_numpy(self.q),
            "n_cal": torch.from_numpy(self.n_cal),
            "level": self.level,
            "support": None if self.support is None else torch.from_numpy(self.support),
            "scores": None if self.scores is None else [torch.from_numpy(a) for a in self.scores],
        }

    @classmethod
    def from_state(cls, s: dict) -> ConformalMargin:
        """Rebuild the margins from `state`'s output (ValueError for another kind)."""
        if s.get("kind") != cls.kind:
            raise ValueError(f"margin: unknown kind {s.get('kind')!r}")
        return cls(
            s["groups"],
            s["regions"],
            np.asarray(s["sigma"]),
            np.asarray(s["q"]),
            np.asarray(s["n_cal"]),
            s["level"],
            local=s.get("local"),
            support=None if s.get("support") is None else np.asarray(s["support"]),
            scores=None if s.get("scores") is None else [np.asarray(a) for a in s["scores"]],
        )


def calibrate_conformal(
    predict: Callable[[np.ndarray], np.ndarray],
    windows: np.ndarray,
    traj_index: np.ndarray,
    groups: dict,
    regions: list,
    level: float = 0.99,
    norm_quantile: float = 0.99,
    floor: float = 2e-4,
    seed: int = 0,
    local_k: int | None = None,
    local_floor: float = 0.05,
    local_model: str = "knn",
    local_ridge: float = 0.01,
    local_coords: Sequence[int] | None = None,
    at: Callable[[np.ndarray], np.ndarray] | None = None,
    support_pad: float | None = None,
) -> ConformalMargin:
    """Calibrate `ConformalMargin` on held-out windows.

    Args:
        predict: callable x0 (B, n) -> predictions (B, K+1, n) (the model the margins are for).
        windows: (M, K+1, n) true backup trajectories (held out from the fit) starting at windows[:, 0].
        traj_index: (M,) the trajectory each window comes from (one window per trajectory and region is kept).
        groups: the output groups, as in `ConformalMargin`.
        regions: the regions, as in `ConformalMargin`.
        level: target joint coverage in (0, 1).
        norm_quantile: quantile of the errors used as normaliser.
        floor: smallest normaliser (m). One-sided errors are often exactly 0; a tiny floor would let one
            window's 0.1 mm decide q for every group.
        seed: seed of the window draw and the split.
        local_k: None, or k for locally normalised margins: the score of a second-half window is divided by
            d(x) = the mean first-half score of its k nearest first-half starts (coordinates scaled by their
            spread), and the margin at x is q d(x) sigma. Still split conformal (d uses the first half only),
            with margins that shrink where the model is accurate (a hovering quadrotor) and grow where it is
            not.
        local_floor: smallest d.
        local_model: "knn" (above; d is piecewise constant in x: it jumps when the nearest starts change) or
            "ridge": log d(x) = a ridge regression (penalty `local_ridge`, standardised coordinates s) of the
            log first-half scores (floored at `local_floor`) on [1, s, s^2], clipped to the range of its
            fitted values. Smooth in x (`ConformalMargin.log_difficulty_and_grad` gives its gradient); still
            split conformal (fitted on the first half only). local_k is ignored for "ridge".
        local_ridge: the ridge penalty of "ridge".
        local_coords: the state coordinates the ridge difficulty uses (None: all). The landing uses the
            altitude and the velocity: they change slowly (no direct input), so the margins do too.
        at: None, or a map x (B, n) -> (B, n) of the state the margins are read at (regions, difficulty): the
            canonical state of a `kcbf.koopman.frame.YawFrameModel`. The margins must then be read there too
            (`kcbf.export.Controller.margins_np`).
        support_pad: None, or the margins are +inf outside the box of the calibration starts (read where
            `at` says), widened by this share of each coordinate's range: a closed loop that leaves the data
            (a lander's saturated voltages tilting the quadrotor beyond anything calibrated) is then not
            certified, and the filter falls back to the backup while it can still recover.

    Returns:
        The calibrated margins.

    Raises:
        ValueError: a level outside (0, 1), an unknown local model, a negative ridge penalty.
    """
    if not 0 < level < 1:
        raise ValueError(f"margin.level: must be in (0, 1), got {level}")
    if local_model not in ("knn", "ridge"):
        raise ValueError(f"margin.local_model: must be knn or ridge, got {local_model!r}")
    if not (math.isfinite(local_ridge) and local_ridge >= 0):
        raise ValueError(f"margin.local_ridge: must be a number >= 0, got {local_ridge}")
    ridge = local_model == "ridge"
    windows = np.asarray(windows, dtype=np.float64)
    M, K1, _ = windows.shape
    rng = np.random.default_rng(seed)
    proto = ConformalMargin(
        groups,
        regions,
        np.ones((len(regions), len(groups), K1)),
        np.ones(len(regions)),
        np.zeros(len(regions)),
        level,
    )
    # the states the margins are read at
    S = windows[:, 0] if at is None else np.asarray(at(windows[:, 0]), dtype=np.float64)
    reg = proto.region_of(S)
    sigma = np.full((len(regions), len(groups), K1), np.inf)
    q = np.full(len(regions), np.inf)
    n_cal = np.zeros(len(regions), dtype=np.int64)
    if support_pad is None:
        support = None
    else:
        span = S.max(axis=0) - S.min(axis=0)
        support = np.stack((S.min(axis=0) - support_pad * span, S.max(axis=0) + support_pad * span))
    scale = np.maximum(S.std(axis=0), 1e-9)
    mean = S.mean(axis=0)
    n_x = windows.shape[2]
    coords = np.arange(n_x) if local_coords is None else np.asarray(list(local_coords), dtype=np.int64)
    if coords.size == 0 or coords.min() < 0 or coords.max() >= n_x or np.unique(coords).size != coords.size:
        raise ValueError(
            f"margin.local_coords: need distinct state indices in [0, {n_x}), got {local_coords}"
        )
    weights = np.zeros((len(regions), 1 + 2 * coords.size))
    log_range = np.zeros((len(regions), 2))
    loc_states = [np.zeros((0, windows.shape[2])) for _ in regions]
    loc_scores = [np.zeros(0) for _ in regions]
    cal_scores = [np.zeros(0) for _ in regions]
    for r in range(len(regions)):
        idx = np.flatnonzero(reg == r)
        if idx.size == 0:
            continue
        # one window per trajectory: shuffle, keep the first occurrence of every trajectory
        idx = idx[rng.permutation(idx.size)]
        _, first = np.unique(traj_index[idx], return_index=True)
        idx = idx[np.sort(first)]
        idx = idx[rng.permutation(idx.size)]
        if idx.size < 4:
            continue
        xs = predict(windows[idx, 0])
        err = np.stack(
            [group_error(xs, windows[idx], c, proto.sides[g]) for g, c in proto.groups.items()], axis=1
        )  # (m, G, K+1)
        half = idx.size // 2
        s = np.maximum(np.quantile(err[:half], norm_quantile, axis=0), floor)  # (G, K+1)
        sigma[r] = s
        scores = (err[half:] / s).max(axis=(1, 2))
        if ridge:
            first_scores = (err[:half] / s).max(axis=(1, 2))
            w, lr = _fit_log_difficulty(S[idx[:half]][:, coords], first_scores, mean[coords],
                                        scale[coords], local_ridge, local_floor)
            weights[r], log_range[r] = w, lr
            B2 = scores.size
            logd, _ = _ridge_log_difficulty(S[idx[half:]], np.repeat(w[None], B2, 0),
                                            np.repeat(lr[None], B2, 0), coords, mean, scale)
            scores = scores / np.exp(logd)
        elif local_k is not None:
            from scipy.spatial import cKDTree

            first = S[idx[:half]]
            first_scores = (err[:half] / s).max(axis=(1, 2))
            kk = min(int(local_k), half)
            _, nb = cKDTree(first / scale).query(S[idx[half:]] / scale, k=kk)
            nb = np.asarray(nb).reshape(scores.size, -1)
            scores = scores / np.maximum(first_scores[nb].mean(axis=1), local_floor)
            loc_states[r], loc_scores[r] = first, first_scores
        n = scores.size
        n_cal[r] = n
        cal_scores[r] = scores
        q[r] = conformal_rank_quantile(scores, level)
        if not np.isfinite(q[r]):
            log.warning(
                "margin.level=%g: region %r has %d quantile windows, a finite margin needs >= %d; its "
                "margins are +inf (the filter falls back there). More calibration trajectories: "
                "margin.calibration_scale", level, regions[r]["name"], n, min_calibration_windows(level))
    if ridge:
        local = {"kind": "ridge", "mean": mean, "scale": scale, "weights": weights, "log_range": log_range,
                 "coords": coords}
        return ConformalMargin(groups, regions, sigma, q, n_cal, level, local=local, support=support,
                               scores=cal_scores)
    local = (
        None
        if local_k is None
        else {
            "kind": "knn",
            "scale": scale,
            "k": int(local_k),
            "floor": float(local_floor),
            "states": loc_states,
            "scores": loc_scores,
        }
    )
    return ConformalMargin(groups, regions, sigma, q, n_cal, level, local=local, support=support,
                           scores=cal_scores)


def group_error(pred: np.ndarray, true: np.ndarray, components, side: str = "both") -> np.ndarray:
    """(B, K+1, n) predictions and truths -> (B, K+1) error of one group (see `ConformalMargin`)."""
    c = list(components)
    if side == "both":
        return np.linalg.norm(pred[..., c] - true[..., c], axis=-1)
    d = pred[..., c[0]] - true[..., c[0]]
    return np.maximum(d, 0.0) if side == "below" else np.maximum(-d, 0.0)


def _ridge_log_difficulty(x, w, log_range, coords, mean, scale, with_grad: bool = True):
    """log d = w . [1, s, s^2] with s = (x_c - mean_c) / scale_c over the coordinates c = `coords`, clipped
    to log_range (gradient 0 where clipped): x (B, n), w (B, 1 + 2c), log_range (B, 2) -> (B,), (B, n) (None
    without `with_grad`)."""
    s = (x[:, coords] - mean[coords]) / scale[coords]
    n = coords.size
    raw = w[:, 0] + (w[:, 1 : 1 + n] * s).sum(axis=1) + (w[:, 1 + n :] * s * s).sum(axis=1)
    lo, hi = log_range[:, 0], log_range[:, 1]
    if not with_grad:
        return np.clip(raw, lo, hi), None
    grad = np.zeros(x.shape)
    grad[:, coords] = (w[:, 1 : 1 + n] + 2 * w[:, 1 + n :] * s) / scale[coords]
    grad[(raw < lo) | (raw > hi)] = 0.0
    return np.clip(raw, lo, hi), grad


def _fit_log_difficulty(x, scores, mean, scale, penalty, floor):
    """Ridge fit of log max(scores, floor) on [1, s, s^2], s = (x - mean) / scale (intercept unpenalised)
    -> weights (1 + 2n,), the fitted values' range [lo, hi] (the clip of `log_difficulty_and_grad`)."""
    s = (x - mean) / scale
    F = np.concatenate((np.ones((x.shape[0], 1)), s, s * s), axis=1)
    y = np.log(np.maximum(scores, floor))
    P = penalty * np.eye(F.shape[1])
    P[0, 0] = 0.0
    w = np.linalg.solve(F.T @ F + P, F.T @ y)
    fit = F @ w
    return w, np.array([max(fit.min(), math.log(floor)), fit.max()])
