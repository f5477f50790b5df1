"""`ConformalFeedback`: the landing filter's past predictions checked against what followed, fed to an
`kcbf.bounds.adaptive.AdaptiveConformal` (``filter.adaptive``; off by default).

The margins bound the error of the *backup* flow's prediction: from the state x_s of call s, the backup
pi applied for K Ts seconds. What the world does next is that flow only while the filter applies the backup,
so only such windows can be checked against the real states. Two sources of feedback:

- ``source: backup`` (what a deployed filter can do): a window is opened at every call where an agent falls
  back with finite margins; at each later call, while that agent keeps falling back, its measured position
  is compared with the prediction at the k that many calls reach (k = (t - s) dt / Ts, when whole). A miss
  at some k is a miss of the window (a round with err = 1, closed at once); a window that reaches k = K
  covered is a round with err = 0; a window whose backup is interrupted gives no feedback. This is
  conservative (misses are seen earlier and more often than covers), but it rarely fires: a landing falls
  back for a whole second seldom. The real loop holds pi(x) over the control period dt (5 ms) where the
  prediction recomputes it every ts (1 ms): that mismatch counts as model error here.
- ``source: simulator`` (a digital twin, for measuring what ACI does): every call's window (every `every`
  calls) is checked against `truth(x_s)`, the true backup flow from x_s by the world simulator, and fed to
  ACI only once the window has elapsed (K Ts after s: no look-ahead). The truth is simulated in batches
  ahead of time (a cost, not information: it is read only when due).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping

import numpy as np

from kcbf.bounds.adaptive import AdaptiveConformal
from kcbf.bounds.conformal import group_error

SOURCES = ("backup", "simulator")


class ConformalFeedback:
    """Pending windows of a landing filter and the ACI rounds they give (module docstring).

    Args:
        aci: the `AdaptiveConformal` whose alpha_t the filter's margins use.
        pos: the state indices of the positions the filter predicts (x, y, z).
        K: the horizon (samples of Ts).
        Ts: the prediction's sample time (s).
        control_period: the filter's call period dt (s); Ts / dt must be a whole number for source backup.
        source: "backup" or "simulator".
        truth: for "simulator", x0 (B, n) -> (B, K+1, n) the true backup flow.
        every: open a window every `every` calls (simulator).
        batch: simulate the truth of this many queued windows at once (simulator).

    Raises:
        ValueError: an unknown source, a missing truth, Ts / dt not whole, group components outside `pos`.
    """

    def __init__(
        self,
        aci: AdaptiveConformal,
        pos: list[int],
        K: int,
        Ts: float,
        control_period: float,
        source: str = "backup",
        truth: Callable[[np.ndarray], np.ndarray] | None = None,
        every: int = 1,
        batch: int = 64,
    ):
        if source not in SOURCES:
            raise ValueError(f"filter.adaptive.source: must be one of {SOURCES}, got {source!r}")
        if source == "simulator" and truth is None:
            raise ValueError("filter.adaptive.source=simulator: the scenario gave the filter no simulator")
        if not (control_period > 0):
            raise ValueError(f"filter.adaptive: needs the control period > 0, got {control_period}")
        ratio = Ts / control_period
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"filter.adaptive: Ts / control period = {ratio:g} must be a whole number")
        self.aci, self.K, self.source, self.truth = aci, int(K), source, truth
        self.pos = list(pos)
        self.ratio = int(round(ratio))
        self.every, self.batch = max(1, int(every)), max(1, int(batch))
        m = aci.margin
        self.groups = []
        for g, comps in m.groups.items():
            if any(c not in pos for c in comps):
                raise ValueError(f"filter.adaptive: margin group {g!r} uses state components {list(comps)} "
                                 f"outside the predicted positions {list(pos)}")
            self.groups.append((g, [pos.index(c) for c in comps], m.sides[g]))
        self._open: dict[int, list] = {}  # backup: agent -> [(s, P (K+1, 3), radii (K+1, G)), ...]
        self._queue: deque = deque()  # simulator: (s, x0 (n,), P (K+1, 3), radii (K+1, G)) awaiting truth
        self._due: deque = deque()  # simulator: (due call, miss)
        self.t = 0

    def _miss(self, p_hat: np.ndarray, p_true: np.ndarray, radii: np.ndarray) -> bool:
        """p_hat, p_true (k, 3), radii (k, G) -> whether some group's error exceeds its radius at some k."""
        for i, (_, c, side) in enumerate(self.groups):
            e = group_error(p_hat[None], p_true[None], c, side)[0]
            if (e > radii[:, i]).any():
                return True
        return False

    def observe(self, X: np.ndarray) -> None:
        """At the start of a call: the measured states X (N, n) close what they can."""
        if self.source == "simulator":
            while self._due and self._due[0][0] <= self.t:
                self.aci.update(self._due.popleft()[1])
            return
        for i, wins in list(self._open.items()):
            keep = []
            for s, P, R in wins:
                j = self.t - s
                if j % self.ratio:
                    keep.append((s, P, R))
                    continue
                k = j // self.ratio
                if self._miss(P[k : k + 1], X[i, self.pos][None], R[k : k + 1]):
                    self.aci.update(True)
                elif k >= self.K:
                    self.aci.update(False)
                else:
                    keep.append((s, P, R))
            self._open[i] = keep

    def record(self, ids: np.ndarray, X: np.ndarray, P: np.ndarray, radii: Mapping[str, np.ndarray],
               usable: np.ndarray, fallback: np.ndarray) -> None:
        """At the end of a call: open windows for its predictions.

        Args:
            ids: (A,) the active agents.
            X: (A, n) their states.
            P: (A, 3, K+1) their predicted positions.
            radii: {group: (A, K+1)} the margins used.
            usable: (A,) a calibrated prediction (finite, in the model's region, finite margins before
                ACI's factor). Margins that ACI made +inf (alpha_t < 0) still open a window: it is a covered
                round (an infinite set covers), without which alpha_t could never rise again.
            fallback: (A,) the agent applies its backup from this call on.
        """
        R = np.stack([np.asarray(radii[g]) for g, _, _ in self.groups], axis=-1)  # (A, K+1, G)
        if self.source == "backup":
            for a, i in enumerate(ids):
                i = int(i)
                if not fallback[a]:
                    self._open.pop(i, None)  # its backup is interrupted: no feedback
                    continue
                if usable[a]:
                    self._open.setdefault(i, []).append((self.t, P[a].T.copy(), R[a].copy()))
        else:
            if self.t % self.every == 0:
                for a in range(ids.size):
                    if usable[a]:
                        self._queue.append((self.t, X[a].copy(), P[a].T.copy(), R[a].copy()))
            if len(self._queue) >= self.batch:
                self.flush()
        self.t += 1

    def flush(self) -> None:
        """Simulate the truth of the queued windows (simulator) and schedule their rounds."""
        if not self._queue:
            return
        items = list(self._queue)
        self._queue.clear()
        true = self.truth(np.stack([x for _, x, _, _ in items]))
        for j, (s, _, P, R) in enumerate(items):
            self._due.append((s + self.K * self.ratio, self._miss(P, true[j][:, self.pos], R)))

    def summary(self) -> dict:
        """The ACI state (`AdaptiveConformal.summary`) and the feedback source."""
        return {**self.aci.summary(), "source": self.source, "level_t": self.aci.level_t,
                "pending": sum(len(w) for w in self._open.values()) + len(self._queue)
                + len(self._due), "horizon_calls": self.K * self.ratio}


def check_adaptive(options: Mapping | None) -> dict | None:
    """The ``filter.adaptive`` node as a plain dict with defaults, None when off.

    Keys: enabled (false), gamma (0.0005), alpha (null: 1 - margin.level), source (backup | simulator),
    every (1), batch (64).
    """
    if options is None:
        return None
    opts = dict(options)
    unknown = set(opts) - {"enabled", "gamma", "alpha", "source", "every", "batch"}
    if unknown:
        raise ValueError(f"filter.adaptive: unknown keys {sorted(unknown)}")
    if not bool(opts.get("enabled", False)):
        return None
    gamma = float(opts.get("gamma", 0.0005))
    if not (math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"filter.adaptive.gamma: must be > 0, got {gamma}")
    return {
        "gamma": gamma,
        "alpha": None if opts.get("alpha") is None else float(opts["alpha"]),
        "source": str(opts.get("source", "backup")),
        "every": int(opts.get("every", 1)),
        "batch": int(opts.get("batch", 64)),
    }
