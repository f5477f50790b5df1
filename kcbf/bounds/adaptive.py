"""`AdaptiveConformal`: online recalibration of `ConformalMargin` from the filter's own past predictions
(adaptive conformal inference, Gibbs & Candes 2021, on the horizon-joint score).

Split conformal covers a new window drawn like the calibration windows; a filtered closed loop is not such a
draw (its states depend on the margins themselves). ACI needs no exchangeability: it keeps a running
miscoverage target alpha_t and, after every window whose truth is known (a *feedback round*), sets

    alpha_{t+1} = alpha_t + gamma (alpha - err_t),    err_t = 1 if the truth left the margins used at t
                                                       (for some group g and some k = 0..K), else 0,

and the margins of round t are q_r(1 - alpha_t) sigma_r[g, k] d(x): region r's stored calibration scores
re-ranked at level 1 - alpha_t (`ConformalMargin.quantile_at`; +inf once 1 - alpha_t asks for more than the
region's windows give, 0 once alpha_t >= 1). For ANY sequence of windows (Gibbs & Candes, Prop. 4.1), over
T feedback rounds

    | (1 / T) sum_t err_t - alpha | <= (max(alpha_1, 1 - alpha_1) + gamma) / (gamma T),

so the miscoverage along the run converges to alpha at rate 1 / (gamma T). It is a long-run average over
the feedback rounds, not a per-step guarantee; and it holds for the rounds that get feedback only: which
windows do is the caller's choice (`kcbf.safety.adaptive.ConformalFeedback` says which and why).
"""

from __future__ import annotations

import math

import numpy as np

from kcbf.bounds.conformal import ConformalMargin


def aci_update(alpha_t: float, alpha: float, gamma: float, miss: bool) -> float:
    """One ACI step: alpha_t + gamma (alpha - err), err = 1 for a miss, 0 for a covered window."""
    return alpha_t + gamma * (alpha - float(bool(miss)))


class AdaptiveConformal:
    """ACI over the regions of calibrated margins (one alpha_t shared by all regions).

    Args:
        margin: the calibrated margins; they must keep their calibration scores (`ConformalMargin.scores`).
        gamma: the step size (> 0). Gibbs & Candes use 0.005; larger reacts faster and wobbles more.
        alpha: the target miscoverage (None: 1 - margin.level).

    Raises:
        ValueError: gamma <= 0, alpha outside (0, 1), margins without scores (naming `filter.adaptive`).
    """

    def __init__(self, margin: ConformalMargin, gamma: float = 0.005, alpha: float | None = None):
        if not (math.isfinite(gamma) and gamma > 0):
            raise ValueError(f"filter.adaptive.gamma: must be > 0, got {gamma}")
        alpha = 1.0 - margin.level if alpha is None else float(alpha)
        if not 0 < alpha < 1:
            raise ValueError(f"filter.adaptive.alpha: must be in (0, 1), got {alpha}")
        if margin.scores is None:
            raise ValueError("filter.adaptive: the checkpoint's margins keep no calibration scores; "
                             "retrain (or recalibrate) them with this version of kcbf")
        self.margin, self.gamma, self.alpha = margin, float(gamma), alpha
        self.alpha_t = alpha
        self.rounds = self.misses = 0
        self._q_base = np.asarray(margin.q, dtype=np.float64)
        self._cache: tuple[float, np.ndarray] | None = None

    @property
    def level_t(self) -> float:
        """The level the margins are read at now, 1 - alpha_t."""
        return 1.0 - self.alpha_t

    def update(self, miss: bool) -> float:
        """Feed one round's outcome (True: the truth left the margins); returns the new alpha_t."""
        self.alpha_t = aci_update(self.alpha_t, self.alpha, self.gamma, miss)
        self.rounds += 1
        self.misses += int(bool(miss))
        return self.alpha_t

    def quantiles(self) -> np.ndarray:
        """(R,) q_r(1 - alpha_t)."""
        if self._cache is None or self._cache[0] != self.alpha_t:
            self._cache = (self.alpha_t, self.margin.quantile_at(self.level_t))
        return self._cache[1]

    def factor(self, regions: np.ndarray) -> np.ndarray:
        """(B,) region indices (`ConformalMargin.region_of`; -1: none) -> (B,) the factor
        q_r(1 - alpha_t) / q_r on the calibrated margins (1 where those are +inf or there is no region: they
        stay +inf)."""
        r = np.asarray(regions, dtype=np.int64)
        out = np.ones(r.shape)
        sel = r >= 0
        qb = self._q_base[r[sel]]
        qt = self.quantiles()[r[sel]]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(np.isfinite(qb) & (qb > 0), qt / np.where(qb > 0, qb, 1.0), 1.0)
        out[sel] = f
        return out

    def summary(self) -> dict:
        """alpha, gamma, alpha_t now, feedback rounds and the miss rate among them."""
        return {
            "alpha": self.alpha,
            "gamma": self.gamma,
            "alpha_t": self.alpha_t,
            "feedback_rounds": self.rounds,
            "feedback_miss_rate": self.misses / self.rounds if self.rounds else float("nan"),
        }
