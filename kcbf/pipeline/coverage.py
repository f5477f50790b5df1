"""Statistical margins where they are used: coverage measured along filtered runs, and calibration on
windows that start where filtered runs go (issue 15).

- `backup_truth`: the true backup flow from given states, by the world simulator (what the prediction plus
  its margins must cover).
- `RecordingFilter`: wraps a filter and keeps, at every call, the active agents' states and the margins the
  filter used there (with `filter.adaptive` these change along the run).
- `coverage_along`: the share of recorded states where the truth stayed within the margins jointly over
  k = 0..K and the output groups, among the states whose margins were finite (where the filter relied on
  them; elsewhere it falls back).
- `closed_loop_windows`: backup windows from states visited by filtered episodes of the configured scenario
  (randomised starts), for `margin.closed_loop` (kcbf.pipeline.training).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcbf.backup.base import sampled_flow_np
from kcbf.bounds.conformal import ConformalMargin


def backup_truth(world, backup, X: np.ndarray, ts: float, Ts: float, K: int, chunk: int = 2048,
                 progress: bool = False) -> np.ndarray:
    """The true backup closed loop from every state: X (B, n) -> (B, K+1, n), input recomputed and held every
    `ts`, sampled every `Ts`, stepped by the world simulator (`kcbf.backup.base.sampled_flow_np`: numpy where
    the world has `step_np`, e.g. the quadrotor, else torch); `progress`: a bar over the states."""
    from tqdm.auto import tqdm

    with tqdm(total=X.shape[0], desc="true backup flows", unit="state", disable=not progress,
              leave=False) as bar:
        return sampled_flow_np(world, backup, X, ts, Ts, K + 1, chunk=chunk, bar=bar)


class RecordingFilter:
    """A filter that records what its margins were asked to cover: at every call, the active agents' states
    X (A, n) and the radii the filter used ({group: (A, K+1)}, `last_radii`), beside whether each agent fell
    back. Attributes of the wrapped filter are passed through.

    Args:
        filt: a filter with `last_radii` after each call (`kcbf.safety.landing.LandingCBFFilter`).
    """

    def __init__(self, filt: Any):
        self.filt = filt
        self.states: list[np.ndarray] = []
        self.radii: list[dict] = []
        self.fallback: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self.__dict__["filt"], name)

    def __call__(self, X, U0, active=None):
        U, infos = self.filt(X, U0, active)
        ids = np.flatnonzero(np.ones(len(infos), bool) if active is None else np.asarray(active, bool))
        if ids.size and self.filt.last_radii is not None:
            self.states.append(np.asarray(X, dtype=np.float64)[ids].copy())
            self.radii.append({g: np.array(r, copy=True) for g, r in self.filt.last_radii.items()})
            self.fallback.append(np.array([infos[i].fallback for i in ids]))
        return U, infos

    def recorded(self) -> tuple[np.ndarray, dict, np.ndarray]:
        """(S, n) states, {group: (S, K+1)} radii and (S,) fallbacks of every recorded agent-step."""
        if not self.states:
            return np.zeros((0, 0)), {}, np.zeros(0, bool)
        radii = {g: np.concatenate([r[g] for r in self.radii]) for g in self.radii[0]}
        return np.concatenate(self.states), radii, np.concatenate(self.fallback)


ROUNDING_M = 1e-12  # `coverage_along`: an error beyond the radius by less than this is rounding, not a miss


def coverage_along(
    margin: ConformalMargin,
    pred: np.ndarray,
    true: np.ndarray,
    radii: dict | np.ndarray,
    tol: float = ROUNDING_M,
) -> dict:
    """Joint coverage of the margins at recorded states.

    Args:
        margin: the margins (their groups and sides).
        pred: (S, K+1, n) the model's predictions from the states.
        true: (S, K+1, n) the true backup flows from them (`backup_truth`).
        radii: {group: (S, K+1)} or (S, K+1, G) the margins used at each state.
        tol: metres an error may exceed its radius by and count as covered: floating-point rounding (the
            sound bound is exactly 0 at k = 0, where the prediction of the present state differs from the
            state by ~1e-16 m, which counted as a miss before).

    Returns:
        {"states", "finite" (states whose margins were all finite: where the filter relied on them),
        "finite_share", "covered" (among the finite), "coverage" (covered / finite), "covered_mask" (S,)
        bool, "finite_mask" (S,) bool}.
    """
    if isinstance(radii, dict):
        radii = np.stack([np.asarray(radii[g]) for g in margin.group_names], axis=-1)
    finite = np.isfinite(radii).all(axis=(1, 2))
    cov = margin.covered(pred, true, radii + tol)
    n_f = int(finite.sum())
    return {
        "states": int(pred.shape[0]),
        "finite": n_f,
        "finite_share": n_f / max(1, pred.shape[0]),
        "covered": int((cov & finite).sum()),
        "coverage": float((cov & finite).sum() / n_f) if n_f else float("nan"),
        "covered_mask": cov,
        "finite_mask": finite,
    }


def perturbed_landing_starts(starts, rng: np.random.Generator, xy: float, z: float) -> list:
    """Hover starts moved by a uniform disc of radius `xy` in x, y and by U[-z, z] in altitude (at least
    0.3 m): the randomised starts of closed-loop calibration and of the coverage measurement."""
    P = np.array(starts, dtype=np.float64)
    r = xy * np.sqrt(rng.uniform(0, 1, P.shape[0]))
    a = rng.uniform(0, 2 * np.pi, P.shape[0])
    P[:, 0] += r * np.cos(a)
    P[:, 1] += r * np.sin(a)
    P[:, 2] = np.maximum(P[:, 2] + rng.uniform(-z, z, P.shape[0]), 0.3)
    return P.tolist()


def closed_loop_windows(cfg, ctrl, world, episodes: int, seed: int, states_per_episode: int,
                        variant=3, start_xy: float = 0.05, start_z: float = 0.2,
                        progress: bool = False, certified_only: bool = False
                        ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Backup windows from states visited by filtered episodes (`margin.closed_loop`).

    Runs `episodes` episodes of the configured scenario (variant `variant`) under the filter of `cfg.filter`
    with the controller's current margins, from hover starts randomised by `perturbed_landing_starts`; draws
    `states_per_episode` of each episode's airborne agent-steps at random (without replacement) and
    simulates the true backup flow from each (`backup_truth`). `progress`: a bar over the episodes, then one
    over the true flows. `certified_only`: draw only from the agent-steps where the filter certified an input
    (no fallback), the states where the margins decide what the robot does (an episode without one gives
    no windows).

    Exchangeability: the windows of one episode are dependent (one closed loop); across episodes they are
    i.i.d. (independent starts). Split conformal is exact for one window per episode; with several per episode
    the margins target the share of visited states covered (the occupancy of a fresh episode), and the
    guarantee holds approximately, better with more episodes. The episodes ran under the margins being
    replaced, so the states a recalibrated filter visits differ a little again (a feedback loop this one
    pass does not close; the coverage measurement along runs is what checks it).

    Returns:
        windows (M, K+1, n), episode index (M,), and {"episodes", "states_visited", "states_drawn_from",
        "windows", "landed", "certified_only"}.
    """
    from kcbf.pipeline.scenarios import make_scenario

    scenario = make_scenario(cfg)
    rng = np.random.default_rng(seed)
    base = [list(p) for p in scenario.starts]
    filt = scenario.build_filter(ctrl, world, cfg.filter, variant)
    starts, ep_idx, visited, pool, landed = [], [], 0, 0, 0
    from tqdm.auto import tqdm

    for e in tqdm(range(int(episodes)), desc="closed-loop calibration episodes", unit="episode",
                  disable=not progress):
        scenario.starts = perturbed_landing_starts(base, rng, start_xy, start_z)
        ep = scenario.run(ctrl, world, filt, variant, rng=rng, progress=False)
        use = np.asarray(ep.arrays["active"], bool)
        visited += int(use.sum())
        if certified_only:
            use = use & ~np.asarray(ep.arrays["fallback"], bool)
        X = ep.arrays["x"][:-1][use]
        pool += X.shape[0]
        landed += int(np.sum(ep.arrays["landed"]))
        pick = rng.choice(X.shape[0], min(int(states_per_episode), X.shape[0]), replace=False)
        starts.append(X[pick])
        ep_idx.append(np.full(pick.size, e))
    scenario.starts = base
    X0 = np.concatenate(starts)
    if X0.shape[0] == 0:
        raise ValueError(f"margin.closed_loop: the {episodes} episodes gave no states to draw from"
                         + (" (certified_only: the filter certified no step)" if certified_only else ""))
    wins = backup_truth(world, ctrl.backup, X0, ctrl.ts, ctrl.Ts, ctrl.K, progress=progress)
    info = {"episodes": int(episodes), "states_visited": int(visited), "states_drawn_from": int(pool),
            "windows": int(X0.shape[0]), "landed": landed, "certified_only": bool(certified_only)}
    return wins, np.concatenate(ep_idx), info
