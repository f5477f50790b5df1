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
   the ceil((n + 1) level)-th smallest score (+inf when n is too small for the level).
4. The margin of a state in that region is q sigma[g, k].

For a new window drawn like the calibration windows of its region, P(err[g, k] <= margin[g, k] for every g
and every k = 0..K) >= level (the split-conformal guarantee; per-k margins would only cover each k on its own,
SPEC §1.4 measured 94-98% joint coverage from per-k 99% margins). States outside every region get +inf.
"""

from __future__ import annotations

import math

import numpy as np
import torch


class ConformalMargin:
    """Calibrated margins (B, K+1, G) for output groups.

    Args:
        groups: {name: components} or {name: {"components": [...], "side": "both" | "below" | "above"}}, e.g.
            {"xy": (0, 1), "z_below": {"components": [2], "side": "below"}}. "both" bounds the error norm
            ||x_k - x_hat_k|| over the components; "below" (one component) bounds how far the truth can lie
            below the prediction, max(x_hat_k - x_k, 0); "above" the other way.
        regions: list of {"name": str, "box": {coord: [lo, hi]}} (an empty box matches every state).
        sigma: (R, G, K+1) normalisers; q: (R,) conformal quantiles; n_cal: (R,) calibration windows used.
        level: target joint coverage.
    """

    kind = "split-conformal"

    def __init__(self, groups: dict, regions: list, sigma, q, n_cal, level: float, local: dict | None = None):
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
        self.margins = self.q[:, None, None] * self.sigma  # (R, G, K+1)
        self.margins[~np.isfinite(self.margins)] = np.inf
        # locally normalised margins: a difficulty d(x) from the k nearest fit-half windows of the region
        self.local = None
        if local is not None:
            from scipy.spatial import cKDTree

            lc = {
                "scale": np.asarray(local["scale"], dtype=np.float64),
                "k": int(local["k"]),
                "floor": float(local["floor"]),
                "states": [np.asarray(a, dtype=np.float64) for a in local["states"]],
                "scores": [np.asarray(a, dtype=np.float64) for a in local["scores"]],
            }
            lc["trees"] = [cKDTree(a / lc["scale"]) if a.shape[0] else None for a in lc["states"]]
            self.local = lc

    def region_of(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B,) region index, -1 where no region matches."""
        out = np.full(x.shape[0], -1, dtype=np.int64)
        for r, reg in enumerate(self.regions):
            inside = out < 0
            for c, (lo, hi) in reg["box"].items():
                inside &= (x[:, c] >= lo) & (x[:, c] <= hi)
            out[inside] = r
        return out

    def difficulty(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(B, n), region indices (B,) -> d(x) (B,): mean fit-half score of the k nearest calibration starts
        of the region (scaled coordinates), at least `floor`; 1 without local normalisation."""
        d = np.ones(x.shape[0])
        if self.local is None:
            return d
        lc = self.local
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
        out = np.full((x.shape[0], self.K + 1, len(self.groups)), np.inf)
        ok = r >= 0
        out[ok] = np.transpose(self.margins[r[ok]], (0, 2, 1))
        if self.local is not None and ok.any():
            out[ok] *= self.difficulty(x[ok], r[ok])[:, None, None]
        return out

    def group(self, name: str) -> int:
        if name not in self.groups:
            raise KeyError(f"margin: no output group {name!r}; has {self.group_names}")
        return self.group_names.index(name)

    def summary(self) -> dict:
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
        out_local = None
        if self.local is not None:
            lc = self.local
            out_local = {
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
        }

    @classmethod
    def from_state(cls, s: dict) -> ConformalMargin:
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
        )


def calibrate_conformal(
    predict,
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
) -> ConformalMargin:
    """Calibrate `ConformalMargin` on held-out windows.

    Args:
        predict: callable x0 (B, n) -> predictions (B, K+1, n) (the model the margins are for).
        windows: (M, K+1, n) true backup trajectories (held out from the fit) starting at windows[:, 0].
        traj_index: (M,) the trajectory each window comes from (one window per trajectory and region is kept).
        groups, regions: see `ConformalMargin`.
        level: target joint coverage in (0, 1).
        norm_quantile: quantile of the errors used as normaliser.
        floor: smallest normaliser (m). One-sided errors are often exactly 0; a tiny floor would let one
            window's 0.1 mm decide q for every group.
        local_k: None, or k for locally normalised margins: the score of a second-half window is divided by
            d(x) = the mean first-half score of its k nearest first-half starts (coordinates scaled by their
            spread), and the margin at x is q d(x) sigma. Still split conformal (d uses the first half only),
            with margins that shrink where the model is accurate (a hovering quadrotor) and grow where it is
            not. local_floor: smallest d.
    """
    if not 0 < level < 1:
        raise ValueError(f"margin.level: must be in (0, 1), got {level}")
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
    reg = proto.region_of(windows[:, 0])
    sigma = np.full((len(regions), len(groups), K1), np.inf)
    q = np.full(len(regions), np.inf)
    n_cal = np.zeros(len(regions), dtype=np.int64)
    scale = np.maximum(windows[:, 0].std(axis=0), 1e-9)
    loc_states = [np.zeros((0, windows.shape[2])) for _ in regions]
    loc_scores = [np.zeros(0) for _ in regions]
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
        if local_k is not None:
            from scipy.spatial import cKDTree

            first = windows[idx[:half], 0]
            first_scores = (err[:half] / s).max(axis=(1, 2))
            kk = min(int(local_k), half)
            _, nb = cKDTree(first / scale).query(windows[idx[half:], 0] / scale, k=kk)
            nb = np.asarray(nb).reshape(scores.size, -1)
            scores = scores / np.maximum(first_scores[nb].mean(axis=1), local_floor)
            loc_states[r], loc_scores[r] = first, first_scores
        n = scores.size
        rank = math.ceil((n + 1) * level)
        n_cal[r] = n
        q[r] = np.sort(scores)[rank - 1] if rank <= n else np.inf
    local = (
        None
        if local_k is None
        else {
            "scale": scale,
            "k": int(local_k),
            "floor": float(local_floor),
            "states": loc_states,
            "scores": loc_scores,
        }
    )
    return ConformalMargin(groups, regions, sigma, q, n_cal, level, local=local)


def group_error(pred: np.ndarray, true: np.ndarray, components, side: str = "both") -> np.ndarray:
    """(B, K+1, n) predictions and truths -> (B, K+1) error of one group (see `ConformalMargin`)."""
    c = list(components)
    if side == "both":
        return np.linalg.norm(pred[..., c] - true[..., c], axis=-1)
    d = pred[..., c[0]] - true[..., c[0]]
    return np.maximum(d, 0.0) if side == "below" else np.maximum(-d, 0.0)
