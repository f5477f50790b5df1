"""PAC flow gains by the scenario approach, for any closed loop kcbf can simulate and differentiate.

Theorem used (the scenario approach for a one-dimensional maximum). Let r_1, ..., r_N be i.i.d. copies of a
real random variable r and r* = max_i r_i. For every eps in (0, 1),

    P^N[ P(r > r*) > eps ] <= (1 - eps)^N,

so with N >= ln(beta) / ln(1 - eps) the violation probability P(r > r*) is <= eps with confidence >= 1 - beta.
(Proof: let t = inf{s: P(r > s) <= eps}; then P(r >= t) >= eps, and P(r > r*) > eps forces r* < t, i.e.
every r_i < t, which has probability (1 - P(r >= t))^N <= (1 - eps)^N.) For eps = 1e-3, beta = 1e-6:
N = 13,809.

What is sampled: the quantity the bound uses, not a pointwise sensitivity. A pointwise sensitivity bound says
nothing about the segment between a state and its anchor, and the bound's flow term G_k |x - x_a| + jump_k
is a difference quotient along that segment (plus a jump where the sampled flow is discontinuous, e.g. a
stop rule). So the random variable is, for a state X drawn from the stated distribution and the C candidate
anchors x_a that `ErrorBound.evaluate` uses at X,

    r(X) = max over candidates a and k = 0..K of ||Phi_k(X) - g Phi_k(x_a)|| / (sum_j w_kj |d_j| + j_k),
    d = X - x_a on the distance coordinates (periodic ones wrapped),

Phi_k(X) simulated by `rollout_unchecked`, g Phi_k(x_a) the anchor's recorded future carried by the
symmetry, and a fixed shape: a gain profile w (K+1, c) and a jump profile j (K+1,) > 0. The flow term is
r* (w |d| + j): gains G = r* w, jump r* j. Then for a new X from the distribution, "some candidate's flow
term at X fails at some k" is exactly r(X) > r*, which has probability <= eps (confidence 1 - beta); where
every flow term holds the bound at X holds (its model term is computed exactly). The shape comes from two
samples drawn independently of the scored one, from the same distribution: w the largest exact sensitivity
||dPhi_k[components] / dx_j|| over a pilot of `n_pilot` states (torch.func.jacfwd of the zero-order-hold
rollout, or the policy's `flow_sensitivity_np`); j, over N more states, the largest flow residual of their
candidates beyond w |d| up to step k (what a discontinuity of the sampled flow leaves, e.g. a stop rule's
extra inner step), at least the policy's declared jump (`flow_gain`'s second output, when it offers one)
and 1e-12 (rounding). The shape only distributes the term over k, the coordinates and the jump; r* carries
the guarantee.
The nearest-anchor search keeps the weights w_K the samples were scored with (`ErrorBound(search_weights=
...)`), so the candidates are the same.

The stated distribution: uniform on a box, the anchors' bounding box in every coordinate (a periodic
coordinate over at most one period), the distance coordinates possibly replaced by `bound.region`. The bound
is +inf outside that box's distance coordinates (the equivariant ones are free: the symmetry carries them).

What it does NOT say: it is a statement about states drawn from that distribution, not about any particular
state or trajectory: a robot's states are not i.i.d. uniform on the box, and a set of probability eps may be
exactly where it drives. It holds for the simulated flow (the system's step, pi held every ts), and for the
anchors and model of this checkpoint (they are fixed before the samples are drawn).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy, rollout_unchecked, sampled_flow_np

ROUNDING = 1e-12  # m, the least jump profile: rounding of the carried futures


def scenario_sample_size(eps: float, beta: float) -> int:
    """The least N with (1 - eps)^N <= beta: ceil(ln beta / ln(1 - eps))."""
    if not (0 < eps < 1 and 0 < beta < 1):
        raise ValueError(f"bound.pac: eps and beta must lie in (0, 1), got eps={eps!r}, beta={beta!r}")
    n = math.ceil(math.log(beta) / math.log1p(-eps))
    while (1 - eps) ** n > beta:  # rounding of the logarithms
        n += 1
    return n


def sampling_box(anchors: np.ndarray, periods: dict[int, float],
                 region: dict[int, tuple[float, float]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The box of the pac distribution: the anchors' bounding box (a periodic coordinate over at most one
    period from its smallest value), coordinates in `region` ({index: (lo, hi)}) replaced. -> lo, hi (n,)."""
    lo, hi = anchors.min(axis=0).astype(np.float64), anchors.max(axis=0).astype(np.float64)
    for j, P in periods.items():
        if P > 0:
            hi[j] = min(hi[j], lo[j] + P)
    for j, (a, b) in (region or {}).items():
        lo[int(j)], hi[int(j)] = float(a), float(b)
    return lo, hi


def sample_uniform(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, d) states uniform on the box [lo, hi] (numpy's PCG64, seeded)."""
    u = np.random.default_rng(seed).random((int(n), lo.size))
    return lo + (hi - lo) * u


def sensitivity_norms(policy: BackupPolicy, states: np.ndarray, ts: float, Ts: float, K: int,
                      coords: tuple[int, ...], components: tuple[int, ...], chunk: int = 2048,
                      bar=None) -> np.ndarray:
    """Exact ||dPhi_k[components] / dx_j|| of the sampled flow at `states` (B, n) -> (B, K+1, len(coords)):
    the policy's `flow_sensitivity_np` (scheme "richardson": the system's own step) when it offers it and
    keeps the base snap, else torch.func.jacfwd of `rollout_unchecked`; `chunk` states at a time."""
    comps, cols = list(components), list(coords)
    fast = callable(getattr(policy, "flow_sensitivity_np", None)) and type(policy).snap is BackupPolicy.snap

    def flow(x0):
        return rollout_unchecked(policy.system, policy, x0[None], ts, Ts, K + 1)[0][:, comps]

    jac = torch.func.vmap(torch.func.jacfwd(flow))
    out = np.empty((states.shape[0], K + 1, len(cols)))
    for s0 in range(0, states.shape[0], chunk):
        x = states[s0:s0 + chunk]
        if fast:
            S = policy.flow_sensitivity_np(x, ts, Ts, K, scheme="richardson")[1][:, :, comps][..., cols]
        else:
            S = jac(torch.from_numpy(np.ascontiguousarray(x))).detach().numpy()[..., cols]
        out[s0:s0 + x.shape[0]] = np.linalg.norm(S, axis=2)
        if bar is not None:
            bar.update(x.shape[0])
    return out


def true_futures(policy: BackupPolicy, states: np.ndarray, ts: float, Ts: float, K: int,
                 components: tuple[int, ...], chunk: int = 2048, bar=None) -> np.ndarray:
    """Phi_k(x)[components] of the sampled flow at `states` (B, n) -> (B, K+1, p) (`sampled_flow_np`: numpy
    where the closed loop has a numpy step, else torch)."""
    return sampled_flow_np(policy.system, policy, states, ts, Ts, K + 1, chunk=chunk, bar=bar,
                           components=components)


def flow_term_ratios(bound, states: np.ndarray, futures: np.ndarray, profile: np.ndarray,
                     jump: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """r(X) of the module docstring at each state: (B, n), true futures (B, K+1, p), the shape's gain
    profile (K+1, c) and jump profile (K+1,) > 0 -> (B,)."""
    out = np.empty(states.shape[0])
    for s0 in range(0, states.shape[0], chunk):
        res, dist = bound.candidate_flow_terms(states[s0:s0 + chunk], futures[s0:s0 + chunk])
        r = res / (dist @ profile.T + jump)  # (B, C, K+1)
        out[s0:s0 + r.shape[0]] = r.reshape(r.shape[0], -1).max(axis=1)
    return out


def excess_residuals(bound, states: np.ndarray, futures: np.ndarray, profile: np.ndarray,
                     chunk: int = 2048) -> np.ndarray:
    """The largest flow residual beyond profile |d| over the candidates of each state, per k: (B, n),
    (B, K+1, p), (K+1, c) -> (K+1,) (the pilot's jump profile before its floor)."""
    out = np.zeros(profile.shape[0])
    for s0 in range(0, states.shape[0], chunk):
        res, dist = bound.candidate_flow_terms(states[s0:s0 + chunk], futures[s0:s0 + chunk])
        out = np.maximum(out, (res - dist @ profile.T).max(axis=(0, 1)))
    return out


def pac_flow_gain(policy: BackupPolicy, make_bound, anchors: np.ndarray, periods: dict[int, float],
                  ts: float, Ts: float, K: int, coords: tuple[int, ...], components: tuple[int, ...],
                  eps: float = 1e-3, beta: float = 1e-6, n_samples: int | None = None, n_pilot: int = 1000,
                  jump: np.ndarray | None = None, region: dict | None = None, seed: int = 0,
                  chunk: int = 2048, progress: bool = False) -> dict:
    """PAC flow term r* (w |d| + j) (module docstring).

    Args:
        make_bound: callable (gains (K+1, c), jump (K+1,), search_weights (c,)) -> `ErrorBound` on the
            checkpoint's anchors; it is called once with the shape (to score the samples) and the caller
            builds the final bound with the returned gains, jump and search weights.
        anchors: (N, n) the anchors' states (the box); periods: {coordinate: period}.
        coords: the bound's distance coordinates; components: the output bounded.
        eps, beta: violation probability and confidence; n_samples: N (default and least:
            `scenario_sample_size`); n_pilot: states of the pilot sample that shapes the gains.
        jump: (K+1,) the policy's declared jump (a floor of the jump profile), or None.
        region: {coordinate: (lo, hi)} replacing the anchors' box on those coordinates.
        seed: the scored samples' seed (the pilot draws with seed + 1, the jump's shape with seed + 2).
        chunk: states per batch (sensitivities, rollouts, scoring).

    Returns:
        {"gains" (K+1, c), "jump" (K+1,), "search_weights" (c,), "ratio" (r*), "region_box" (lo, hi),
        "assumptions" (plain values)}.
    """
    from tqdm.auto import tqdm

    n_min = scenario_sample_size(eps, beta)
    N = n_min if n_samples is None else int(n_samples)
    if N < n_min:
        raise ValueError(f"bound.pac.samples: {N} < {n_min}, the least that gives eps={eps:g} at "
                         f"beta={beta:g}")
    if int(n_pilot) < 1:
        raise ValueError(f"bound.pac.pilot: must be >= 1, got {n_pilot}")
    lo, hi = sampling_box(anchors, periods, region)
    t0 = time.perf_counter()
    with tqdm(total=int(n_pilot) + 2 * N, desc="bound.gains=pac", unit="state", disable=not progress,
              leave=False) as bar:
        pilot = sample_uniform(lo, hi, n_pilot, seed + 1)
        S = sensitivity_norms(policy, pilot, ts, Ts, K, coords, components, chunk=chunk, bar=bar)
        _finite(S, pilot, "its exact sensitivity")
        w = np.maximum(S.max(axis=0), 1e-12)  # (K+1, c), positive: the search weights w_K are the final ones
        provisional = make_bound(w, np.zeros(K + 1), w[-1])
        Y = sample_uniform(lo, hi, N, seed + 2)
        fut_Y = true_futures(policy, Y, ts, Ts, K, components, chunk=chunk, bar=bar)
        _finite(fut_Y, Y, "the simulated flow")
        excess = excess_residuals(provisional, Y, fut_Y, w, chunk=chunk)
        j = np.maximum.accumulate(np.maximum(excess, ROUNDING))
        if jump is not None:
            j = np.maximum(j, np.asarray(jump, dtype=np.float64))
        t_pilot = time.perf_counter() - t0
        X = sample_uniform(lo, hi, N, seed)
        fut = true_futures(policy, X, ts, Ts, K, components, chunk=chunk, bar=bar)
        _finite(fut, X, "the simulated flow")
        r = flow_term_ratios(provisional, X, fut, w, j, chunk=chunk)
    r_star = float(r.max())
    box_cols = [c for c in coords if not periods.get(c, 0) > 0]
    rlo, rhi = np.full(lo.size, -np.inf), np.full(lo.size, np.inf)
    rlo[box_cols], rhi[box_cols] = lo[box_cols], hi[box_cols]
    assumptions = {
        "source": "scenario approach for a one-dimensional maximum (kcbf.bounds.pac)",
        "eps": float(eps),
        "beta": float(beta),
        "n_samples": int(N),
        "n_pilot": int(n_pilot),
        "distribution": "uniform on the box " + box_text(lo, hi),
        "box": {"lo": lo.tolist(), "hi": hi.tolist()},
        "statistic": "max over the bound's candidate anchors and k of the flow residual / "
                     "(w . |x - x_a| + j)",
        "shape": "w: largest exact sensitivity over the pilot; j: largest residual beyond w |d| up to k over "
                 "N more states" + (", at least the policy's declared jump" if jump is not None else ""),
        "ratio": r_star,
        "seed": int(seed),
        "region": "the distance coordinates within " + box_text(rlo, rhi),
        "time_s": time.perf_counter() - t0,
        "time_pilot_s": t_pilot,
    }
    return {"gains": r_star * w, "jump": r_star * j, "search_weights": w[-1].copy(), "ratio": r_star,
            "region_box": (rlo, rhi), "assumptions": assumptions}


def _finite(values: np.ndarray, states: np.ndarray, what: str) -> None:
    """Refuse a sample where the flow (or its sensitivity) is not finite: the bound cannot hold there."""
    bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)
    if bad.any():
        first = np.array2string(states[np.flatnonzero(bad)[0]], precision=4)
        raise ValueError(
            f"bound.gains=pac: {what} is not finite at {int(bad.sum())} of the {bad.size} sampled states "
            f"(e.g. {first}); the pac distribution is uniform on the anchors' bounding box: narrow it with "
            f"bound.region, or use bound.gains=estimated"
        )


def box_text(lo: np.ndarray, hi: np.ndarray) -> str:
    """'{j: [lo, hi], ...}' over the coordinates with a finite side ('{}': none)."""
    finite = np.isfinite(lo) | np.isfinite(hi)
    items = [f"{j}: [{lo[j]:.6g}, {hi[j]:.6g}]" for j in np.flatnonzero(finite)]
    return "{" + ", ".join(items) + "}"
