"""Offline construction of an `ErrorBound` from a fitted model and its data."""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.bounds.error_bound import ErrorBound
from kcbf.bounds.flow_gain import estimate_flow_gain
from kcbf.bounds.pac import box_text, pac_flow_gain
from kcbf.bounds.pwa import AffineLoop, affine_loop, certify_affine_loop, mode_coordinates, verify_loop
from kcbf.bounds.smooth import NotCertifiable, certify_smooth_loop, interval_region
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


log = logging.getLogger(__name__)

GAINS = ("auto", "certified", "pac", "estimated")  # bound.gains
CERTIFIERS = ("auto", "policy", "pwa", "interval")  # bound.certifier: which proof certified gains come from
# bound.interval: the interval certifier's options (kcbf.bounds.smooth.certify_smooth_loop)
INTERVAL_OPTIONS = {"cells": 4096, "rho": 0.05, "max_dims": 2, "chunk": 8192, "kinks": "hull"}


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
    gains: str = "auto",
    pac: dict | None = None,
    region: dict | None = None,
    progress: bool = False,
    certifier: str = "auto",
    interval: dict | None = None,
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
        gains: how the flow gains are obtained (`bound.gains`; the kinds of `kcbf.bounds.kinds`):
            "certified": by proof, the first of `certifier` that applies; ValueError when none does;
            "pac": the scenario approach (`kcbf.bounds.pac`, options `pac`);
            "estimated": the largest of 256 sampled sensitivities x 1.5 (`estimate_flow_gain`);
            "auto" (default): certified when a proof applies, else pac (the reasons logged).
        certifier: which proofs give certified gains (`bound.certifier`), "auto" (default) trying in order:
            "policy": the policy's own `flow_gain` (hand-derived, e.g. the Dubins brake-and-turn);
            "pwa": kcbf's piecewise-affine certifier (`kcbf.bounds.pwa`: a policy declaring
                `clipped_affine_feedback` on a system declaring `linear_dynamics`);
            "interval": kcbf's interval certifier of the step as written in torch (`kcbf.bounds.smooth`),
                where the symmetry has at most `interval.max_dims` distance coordinates.
            A named one is the only one tried (e.g. "interval" to compare with the policy's own gains).
        interval: options of the interval certifier {"cells": 4096, "rho": 0.05, "max_dims": 2,
            "chunk": 8192, "kinks": "hull"} (`kcbf.bounds.smooth.certify_smooth_loop`).
        pac: {"eps": 1e-3, "beta": 1e-6, "samples": None (the least N), "pilot": 1000, "chunk": 2048}.
        region: {coordinate: [lo, hi]} of distance coordinates: the pac distribution's box there (default: the
            anchors' bounding box), or a box the piecewise-affine certificate must cover besides the anchors'.
        progress: a progress bar for the pac samples.

    Returns:
        The bound, ready to evaluate and to store (`ErrorBound.state`).
    """
    if gains not in GAINS:
        raise ValueError(f"bound.gains: must be one of {', '.join(GAINS)}; got {gains!r}")
    if certifier not in CERTIFIERS:
        raise ValueError(f"bound.certifier: must be one of {', '.join(CERTIFIERS)}; got {certifier!r}")
    iopts = _interval_options(interval)
    K, comps = model.K, symmetry.components
    windows, _ = data.windows(K, absorbing=absorbing_states(policy, ts))
    if max_anchors is not None and windows.shape[0] > int(max_anchors):
        pick = np.sort(np.random.default_rng(seed).choice(windows.shape[0], int(max_anchors), replace=False))
        windows = windows[pick]
    win = torch.from_numpy(windows)
    rel = symmetry.relative(windows)
    times = torch.arange(K + 1, dtype=torch.float64) * data.Ts
    dcoords = symmetry.distance_coords
    region = {int(j): (float(a), float(b)) for j, (a, b) in (region or {}).items()}
    bad = sorted(set(region) - set(dcoords))
    if bad:
        raise ValueError(f"bound.region: coordinate {bad[0]} is not a distance coordinate of the symmetry "
                         f"{symmetry.kind!r} (those are {list(dcoords)})")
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

    common = dict(n_candidates=n_candidates, ood_distance=float(ood_margin), groups=groups)
    t0 = time.perf_counter()
    extra: dict = {}  # region_box, search_weights
    assumptions = _model_assumptions(policy, ts, data.Ts)
    proof = None
    if gains in ("auto", "certified"):
        proof, reasons = _first_proof(certifier, res, policy, ts, windows[:, 0], symmetry, region, iopts,
                                      round(data.Ts / ts), K)
        if proof is None:
            why = "; ".join(reasons)
            if gains == "certified":
                raise ValueError(f"bound.gains=certified: no certificate for this closed loop: {why}; use "
                                 f"bound.gains=pac (or auto) or estimated")
            log.warning("bound.gains=auto: no certificate for this closed loop (%s); pac gains instead", why)
    if proof is not None and proof[0] == "policy":
        kind = "certified"
        G, jump = res
        assumptions.update(source=f"{type(policy).__qualname__}.flow_gain (a certificate of the policy)",
                           region=f"{type(policy).__qualname__}.certified_region")
    elif proof is not None and proof[0] == "pwa":
        loop = proof[1]
        kind = "certified"
        G, jump, box, summary = _affine_gains(loop, policy, windows[:, 0], dcoords, comps, region,
                                              round(data.Ts / ts), K)
        extra["region_box"] = box
        assumptions.update(
            source="piecewise-affine certifier (kcbf.bounds.pwa): the RK4 map of x' = F x + G u with "
                   "u = clip(L x + l, lo, hi), the policy's clipped_affine_feedback and the system's "
                   "linear_dynamics, checked against the code at the anchors",
            region=f"the box {box_text(*box)} and {type(policy).__qualname__}.certified_region",
            rounding="not included (~1e-15 relative)",
            **summary,
        )
    elif proof is not None:  # interval
        kind = "certified"
        G, jump, box, summary = proof[1]
        extra["region_box"] = box
        system = policy.system
        assumptions.update(
            source=f"interval certifier (kcbf.bounds.smooth): {type(system).__qualname__}.step, "
                   f"{type(policy).__qualname__}.__call__ and .snap as written in torch, evaluated in "
                   f"interval arithmetic with derivatives on {summary['cells']} cells of the distance "
                   f"coordinates",
            region=f"the box {box_text(*box)} of the distance coordinates and "
                   f"{type(policy).__qualname__}.certified_region; the other coordinates at 0, by the "
                   f"symmetry {symmetry.kind!r} (the flow commutes with it and moves the output by "
                   f"isometries)",
            inner_step=f"{type(system).__qualname__}.step with dt = ts = {ts:g} s, {round(data.Ts / ts)} per "
                       f"recorded step",
            rounding="not included (~1e-15 relative per operation)",
            **summary,
        )
    elif gains in ("auto", "pac"):
        kind = "pac"
        opts = dict(pac or {})
        unknown = sorted(set(opts) - {"eps", "beta", "samples", "pilot", "chunk"})
        if unknown:
            raise ValueError(f"bound.pac.{unknown[0]}: unknown option; known: eps, beta, samples, pilot, "
                             f"chunk")
        periods = {**{int(j): float(P) for j, P in dict(policy.system.periodic_coords).items()},
                   **dict(zip(dcoords, symmetry.periods, strict=True))}

        def make_bound(g, j, sw):
            return ErrorBound(comps, symmetry, windows[:, 0], rel, g, j, False, policy.certified_region,
                              kind="pac", search_weights=sw, **common)

        out = pac_flow_gain(
            policy, make_bound, windows[:, 0], periods, ts, data.Ts, K, dcoords, comps,
            eps=float(opts.get("eps", 1e-3)), beta=float(opts.get("beta", 1e-6)),
            n_samples=opts.get("samples"), n_pilot=int(opts.get("pilot", 1000)),
            jump=None if res is None else res[1].numpy(), region=region, seed=seed,
            chunk=int(opts.get("chunk", 2048)), progress=progress,
        )
        G, jump = torch.from_numpy(out["gains"]), torch.from_numpy(out["jump"])
        extra.update(region_box=out["region_box"], search_weights=out["search_weights"])
        assumptions.update(out["assumptions"])
    else:
        kind = "estimated"
        G = estimated(dcoords)
        jump = torch.zeros(K + 1, dtype=torch.float64)
        assumptions.update(source="the largest exact sensitivity at <= 256 anchors x 1.5 "
                                  "(kcbf.bounds.flow_gain.estimate_flow_gain): an estimate, no guarantee",
                           region=f"{type(policy).__qualname__}.certified_region")
    assumptions["gains"] = kind
    assumptions.setdefault("time_s", time.perf_counter() - t0)

    fo = None
    if first_order is not None:
        fo = first_order_terms(
            policy, windows, rel, symmetry, G[-1].numpy(), ts, data.Ts, K, seed=seed, **first_order
        )
        assumptions["first_order"] = "remainder constant M estimated from pairs of anchors (an estimate)"
    p2 = None
    if prop2:
        p2 = _prop2_constants(model, data, policy, times, all_coords, comps, ts, lipschitz_box, estimated)
    # mu is weighted by the k = K gains, so the out-of-distribution threshold is in metres of bound
    return ErrorBound(
        comps,
        symmetry,
        windows[:, 0],
        rel,
        G,
        jump,
        kind == "certified",
        policy.certified_region,
        prop2=p2,
        first_order=fo,
        kind=kind,
        assumptions=assumptions,
        **common,
        **extra,
    )


def _prop2_constants(model, data, policy, times, all_coords, comps, ts, lipschitz_box, estimated) -> dict:
    """The constants of the paper's Proposition 2 (a diagnostic, `ErrorBound.prop2`)."""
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
        jump_full = torch.zeros(len(times), dtype=torch.float64)
    else:
        gains_full, jump_full = full
    return {
        "norms": model.norms(comps).numpy(),
        "L": L,
        "eps_max": eps_max,
        "data": all_states,
        "gains_full": gains_full.numpy(),
        "jump": jump_full.numpy(),
    }


def _model_assumptions(policy: BackupPolicy, ts: float, Ts: float) -> dict:
    """The model every kind of gains is stated for: the sampled flow the data record (plain values)."""
    system = policy.system
    pol = type(policy).__qualname__
    snap = "" if type(policy).snap is BackupPolicy.snap else f", {pol}.snap after each step"
    return {
        "model": (f"the sampled backup flow: {type(system).__qualname__}.step with {pol}(x) held every ts"
                  f"{snap}, recorded every Ts"),
        "ts": float(ts),
        "Ts": float(Ts),
    }


def _interval_options(opts: dict | None) -> dict:
    """bound.interval with its defaults, checked (ValueError naming the key)."""
    opts = dict(opts or {})
    unknown = sorted(set(opts) - set(INTERVAL_OPTIONS))
    if unknown:
        raise ValueError(f"bound.interval.{unknown[0]}: unknown option; known: {', '.join(INTERVAL_OPTIONS)}")
    out = {**INTERVAL_OPTIONS, **{k: v for k, v in opts.items() if v is not None}}
    for key in ("cells", "max_dims", "chunk"):
        if isinstance(out[key], bool) or not float(out[key]).is_integer() or int(out[key]) < 1:
            raise ValueError(f"bound.interval.{key}: must be an integer >= 1, got {out[key]!r}")
        out[key] = int(out[key])
    if not (0 <= float(out["rho"]) < 10):
        raise ValueError(f"bound.interval.rho: must lie in [0, 10), got {out['rho']!r}")
    out["rho"] = float(out["rho"])
    if out["kinks"] not in ("hull", "split"):
        raise ValueError(f"bound.interval.kinks: must be hull or split, got {out['kinks']!r}")
    return out


def _first_proof(certifier: str, res, policy: BackupPolicy, ts: float, starts: np.ndarray, symmetry: Symmetry,
                 region: dict, iopts: dict, n_inner: int, K: int):
    """The first certifier of `certifier`'s order that applies -> ((name, what it gives) or None, the
    reasons of those that did not)."""
    order = ("policy", "pwa", "interval") if certifier == "auto" else (certifier,)
    reasons = []
    for name in order:
        if name == "policy":
            if res is not None:
                return ("policy", res), reasons
            reasons.append("policy: the backup policy offers no flow_gain for this output")
        elif name == "pwa":
            loop = affine_loop(policy, ts)
            if isinstance(loop, AffineLoop):
                return ("pwa", loop), reasons
            reasons.append(f"pwa: kcbf's piecewise-affine certifier does not apply ({loop})")
        else:
            try:
                box = interval_region(starts, symmetry.distance_coords, symmetry.periods, region,
                                      iopts["max_dims"])
                G, jump, summary = certify_smooth_loop(
                    policy, ts, n_inner, K, tuple(symmetry.distance_coords), tuple(symmetry.components),
                    *box, cells=iopts["cells"], rho=iopts["rho"], chunk=iopts["chunk"], kinks=iopts["kinks"])
            except NotCertifiable as err:
                reasons.append(f"interval: kcbf's interval certifier does not apply ({err})")
                continue
            return ("interval", (torch.from_numpy(G), torch.from_numpy(jump), box, summary)), reasons
    return None, reasons


def _affine_gains(loop: AffineLoop, policy: BackupPolicy, starts: np.ndarray, dcoords, comps, region: dict,
                  n_inner: int, K: int):
    """Certified gains of a clipped affine loop (`kcbf.bounds.pwa`) on the box that holds the anchors (and
    `region`) in the piece-deciding distance coordinates, the others free -> gains, jump (torch), the box
    (lo, hi) (n,) each, a summary (plain values)."""
    n = starts.shape[1]
    S = set(mode_coordinates(loop).tolist())
    periodic = {int(j) for j, P in dict(policy.system.periodic_coords).items() if P > 0}
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    for j in sorted(S & set(dcoords) - periodic):
        a, b = float(starts[:, j].min()), float(starts[:, j].max())
        if j in region:
            a, b = min(a, region[j][0]), max(b, region[j][1])
        lo[j], hi[j] = a, b
    pick = np.random.default_rng(0).choice(starts.shape[0], min(2000, starts.shape[0]), replace=False)
    verify_loop(loop, policy, starts[np.sort(pick)])
    G, summary = certify_affine_loop(loop, lo, hi, n_inner, K, tuple(dcoords), tuple(comps))
    return torch.from_numpy(G), torch.zeros(K + 1, dtype=torch.float64), (lo, hi), summary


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
