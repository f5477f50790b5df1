"""Offline construction of an `ErrorBound` from a fitted model and its data."""

from __future__ import annotations

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.bounds.error_bound import ErrorBound
from kcbf.bounds.flow_gain import estimate_flow_gain
from kcbf.data.dataset import TrajectoryDataset
from kcbf.koopman.edmd import lifted_residuals
from kcbf.koopman.model import KoopmanModel
from kcbf.systems.symmetry import Symmetry


def absorbing_states(policy: BackupPolicy, ts: float):
    """States the backup loop leaves fixed once its discrete-time stop rule is applied
    (f_pi(snap(x)) == 0): (S, n) -> (S,) bool. A recorded trajectory ending in one is padded with copies of
    its last state; the stop rule's own ambiguity (e.g. a recorded v = 1e-16 instead of 0) is what the
    policy's jump term covers."""

    def fn(x: np.ndarray) -> np.ndarray:
        xt = policy.snap(torch.as_tensor(x, dtype=torch.float64), ts)
        return (policy.closed_loop(xt).abs().amax(dim=1) == 0).numpy()

    return fn


def build_error_bound(
    model: KoopmanModel,
    data: TrajectoryDataset,
    policy: BackupPolicy,
    symmetry: Symmetry,
    ts: float,
    n_candidates: int = 8,
    ood_margin: float = 0.05,
    lipschitz_box: tuple | None = None,
    max_anchors: int | None = None,
    seed: int = 0,
    prop2: bool = True,
    first_order: dict | None = None,
    groups: dict | None = None,
) -> ErrorBound:
    """Compute every offline constant of the bound.

    Args:
        model: fitted Koopman model (horizon K, sampling period = data.Ts).
        data: the training trajectories; anchors are all windows with a recorded K-step future.
        policy: the backup policy (its certified `flow_gain`, else estimated gains).
        symmetry: the flow symmetry (`ControlAffineSystem.symmetry`); its components are the bounded output.
        ts: inner zero-order-hold step of the data (needed by the flow gains).
        n_candidates: nearest anchors tried per query (the bound is the minimum over them).
        ood_margin: a state is flagged far from data when its flow term at k = K exceeds this (metres).
        lipschitz_box: (lo, hi) box for the dictionary's Lipschitz constant (default: the data's range).
        max_anchors: keep at most this many windows as anchors (drawn at random, seeded; every anchor gives a
            valid bound, so fewer anchors only loosen it). None keeps all: a K = 100 quadrotor data set has
            ~10^5 windows, 100 steps each.
        seed: seed of the anchor draw.
        prop2: also store the constants of the paper's Proposition 2 (a diagnostic; it keeps every data
            state in the checkpoint).
        first_order: None, or {"anchors": N1, "region": {coord: [lo, hi]}, "inflate": 1.5, "pairs": 4}: store
            the true flow sensitivity at N1 anchors (those in `region` first) for the first-order flow term
            (`first_order_terms`); needs a policy with the capability `flow_sensitivity_np` (`BackupPolicy`).
        groups: {name: indices into the bounded components} bounded separately, e.g. {"xy": [0, 1], "z": [2]}.

    Returns:
        The bound, ready to evaluate and to store (`ErrorBound.state`).
    """
    K, comps = model.K, symmetry.components
    windows, _ = data.windows(K, absorbing=absorbing_states(policy, ts))
    if max_anchors is not None and windows.shape[0] > int(max_anchors):
        pick = np.sort(np.random.default_rng(seed).choice(windows.shape[0], int(max_anchors), replace=False))
        windows = windows[pick]
    win = torch.from_numpy(windows)
    rel = symmetry.relative(windows)
    times = torch.arange(K + 1, dtype=torch.float64) * data.Ts
    dcoords = symmetry.distance_coords
    res = (
        policy.flow_gain(times, dcoords, comps, ts=ts)
        if dcoords
        else (torch.zeros(K + 1, 0), torch.zeros(K + 1))
    )
    all_coords = tuple(range(model.n))
    estimate: dict = {}

    def estimated(coords) -> torch.Tensor:
        # one sensitivity pass (autograd, or the policy's `flow_sensitivity_np`) over all coordinates serves
        # both the bound and the Prop. 2 diagnostic
        if "full" not in estimate:
            estimate["full"] = estimate_flow_gain(policy, win[:, 0], ts, data.Ts, K, all_coords, comps)
        return estimate["full"][:, list(coords)]

    certified = res is not None
    if res is None:
        gains = estimated(dcoords)
        jump = torch.zeros(K + 1, dtype=torch.float64)
    else:
        gains, jump = res

    fo = None
    if first_order is not None:
        fo = first_order_terms(
            policy, windows, rel, symmetry, gains[-1].numpy(), ts, data.Ts, K, seed=seed, **first_order
        )
    if not prop2:
        return ErrorBound(
            comps,
            symmetry,
            windows[:, 0],
            rel,
            gains,
            jump,
            certified,
            policy.certified_region,
            n_candidates=n_candidates,
            ood_distance=float(ood_margin),
            first_order=fo,
            groups=groups,
        )
    # Proposition 2 constants (diagnostic)
    X, Xp = data.pairs()
    d = model.dictionary
    with torch.no_grad():
        Z = d(torch.from_numpy(X)).numpy()
        Zp = d(torch.from_numpy(Xp)).numpy()
    eps_max = float(lifted_residuals(model.A.numpy(), Z, Zp).max())
    all_states = np.concatenate([data.x[i, :L] for i, L in enumerate(data.lengths)])
    lo, hi = lipschitz_box if lipschitz_box is not None else (all_states.min(0), all_states.max(0))
    L = d.lipschitz_bound(lo, hi)
    full = policy.flow_gain(times, all_coords, comps, ts=ts)
    if full is None:
        gains_full = estimated(all_coords)
        jump_full = torch.zeros(K + 1, dtype=torch.float64)
    else:
        gains_full, jump_full = full
    p2 = {
        "norms": model.norms(comps).numpy(),
        "L": L,
        "eps_max": eps_max,
        "data": all_states,
        "gains_full": gains_full.numpy(),
        "jump": jump_full.numpy(),
    }

    # mu is weighted by the k = K gains, so the out-of-distribution threshold is in metres of bound
    return ErrorBound(
        comps,
        symmetry,
        windows[:, 0],
        rel,
        gains,
        jump,
        certified,
        policy.certified_region,
        n_candidates=n_candidates,
        ood_distance=float(ood_margin),
        prop2=p2,
        first_order=fo,
        groups=groups,
    )


def first_order_terms(
    policy: BackupPolicy,
    windows: np.ndarray,
    rel: np.ndarray,
    symmetry: Symmetry,
    weights: np.ndarray,
    ts: float,
    Ts: float,
    K: int,
    anchors: int = 2000,
    region: dict | None = None,
    inflate: float = 1.5,
    pairs: int = 4,
    seed: int = 0,
    chunk: int = 200,
) -> dict:
    """Constants of the first-order flow term of `ErrorBound` (its docstring).

    Picks up to `anchors` windows (those whose start lies in the box `region` first, then at random), stores
    S = dPhi_k[components]/dx[distance coords] at their starts (float32; the derivative of the sampled
    zero-order-hold map by the policy's capability `flow_sensitivity_np`, scheme="rk4"), and estimates the
    remainder constant M_k = inflate * max over pairs of nearby picked anchors (a, b) of
    2 ||rel_b,k - rel_a,k - S_a,k delta|| / (sum_j w_j |delta_j|)^2 (an estimate, like estimated gains).

    Returns {"index", "S", "M", "weights"} for `ErrorBound(first_order=...)`.
    """
    from scipy.spatial import cKDTree

    flow = getattr(policy, "flow_sensitivity_np", None)
    if not callable(flow):
        name = getattr(policy, "name", type(policy).__name__)
        raise ValueError(
            f"bound.first_order: backup policy {name!r} offers no exact flow sensitivity (the "
            f"capability flow_sensitivity_np of kcbf.backup.base.BackupPolicy); set "
            f"bound.first_order=null or use a backup that offers it (e.g. hover_pd)"
        )
    rng = np.random.default_rng(seed)
    starts = windows[:, 0]
    inside = np.ones(starts.shape[0], dtype=bool)
    for c, (lo, hi) in (region or {}).items():
        inside &= (starts[:, int(c)] >= float(lo)) & (starts[:, int(c)] <= float(hi))
    first = rng.permutation(np.flatnonzero(inside))
    rest = rng.permutation(np.flatnonzero(~inside))
    index = np.sort(np.concatenate([first, rest])[: int(anchors)])
    comps, dc = list(symmetry.components), list(symmetry.distance_coords)
    S = np.empty((index.size, K + 1, len(comps), len(dc)), dtype=np.float32)
    for s0 in range(0, index.size, chunk):
        sel = index[s0 : s0 + chunk]
        _, Sf = flow(starts[sel], ts, Ts, K, scheme="rk4")
        S[s0 : s0 + sel.size] = Sf[:, :, comps][..., dc]
    w = np.where(weights > 0, weights, 1e-12)
    xa = starts[index][:, dc]
    tree = cKDTree(xa * w)
    _, nb = tree.query(xa * w, k=min(pairs + 1, index.size))
    nb = np.asarray(nb).reshape(index.size, -1)  # one anchor: cKDTree gives a 1-D answer
    M = np.zeros(K + 1)
    for col in range(1, nb.shape[1]):
        b = nb[:, col]
        delta = xa[b] - xa  # (N1, c)
        lin = np.einsum("nkpq,nq->nkp", S.astype(np.float64), delta)
        r = np.linalg.norm(rel[index[b]] - rel[index] - lin, axis=-1)  # (N1, K+1)
        dw = np.abs(delta) @ w
        ok = dw > 0
        M = np.maximum(M, (2 * r[ok] / (dw[ok, None] ** 2)).max(axis=0))
    return {"index": index, "S": S, "M": float(inflate) * M, "weights": w}
