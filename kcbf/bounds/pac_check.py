"""A PAC check of a whole bound on a stated box (`bound.pac_check`): the scenario approach applied to the
bound as built, whatever its constants are (estimated gains, an estimated first-order remainder, ...).

The bound's worst-case terms scale with one number c: the flow term (gains G and jump j) and the first-order
remainder M_k / 2 (sum_j w_j |delta_j|)^2 all grow linearly in c, the model terms (the recorded futures
against the prediction, exact) do not. `scaled_bound(bound, c)` is the bound with c G, c j, c M. Every part
the bound reports (the whole output, each group, the one-sided parts of a one-component group) is a minimum
over candidates of "exact term + c x worst-case term", clipped to [0, the two-sided part] for the one-sided
ones, so each is nondecreasing in c, and so is the event

    covers(X, c): at every k = 0..K, the true future at X lies within every part of scaled_bound(bound, c)
    (up to COVER_TOL of rounding; +inf, outside the bound's region, always covers).

Let c(X) = min{c >= 0: covers(X, c)}. For X_1..X_N i.i.d. from the stated distribution P, the scenario
approach for a one-dimensional maximum (`kcbf.bounds.pac`, its proof) gives: with c* >= max_i c(X_i),

    P^N[ P_X(not covers(X, c*)) > eps ] <= (1 - eps)^N,

so N >= ln(beta) / ln(1 - eps) samples (13,809 for eps = 1e-3, beta = 1e-6) make the bound scaled by c* fail
at a state drawn from P with probability <= eps, at confidence 1 - beta. `pac_scale` finds c* by bisection on
the bound's own evaluation (the code the filter runs, not a re-derivation), to a relative `rel_tol`, rounded
up (every sample covered at the returned value).

Never tighter: the bound kcbf keeps is scaled by max(c*, 1). Where c* < 1 the bound as built already holds
at that level on P and is left as it is (its constants are used outside the box too, where nothing was
checked); where c* > 1 its worst-case terms are enlarged everywhere. The record states c* either way.

Several boxes (`bound.pac_check.boxes`, `combine_checks`): each box is checked on its own N samples and the
bound is kept at the largest scale any of them needs (at least 1); covering grows with the scale, so every
box's statement holds at the kept scale, all of them at once with confidence 1 - m beta.

What the kind means (`ErrorBound.kinds_np`): "pac" at a state inside the box (the support of P), the bound's
own kind elsewhere; like every pac statement it is about a state drawn from P, not about a particular state
or trajectory, and it holds for the simulated flow the truth was computed with (the system's step, the
policy held every ts) and for this checkpoint's model, anchors and constants (all fixed before the samples
are drawn).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from kcbf.bounds.kinds import strongest
from kcbf.bounds.pac import box_text, sample_uniform, scenario_sample_size

if TYPE_CHECKING:
    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.export import Controller

COVER_TOL = 1e-12  # m: rounding of the prediction of the present against the state (the bound is 0 there)
PAC_CHECK_OPTIONS = ("box", "boxes", "eps", "beta", "samples", "seed", "rel_tol", "chunk")


def scaled_bound(bound: ErrorBound, c: float) -> ErrorBound:
    """A shallow copy of `bound` with its worst-case terms times c: gains, jump and the first-order remainder
    constants M (and the distance weights, the k = K gains, as a bound built with c G has them). The
    candidates are the same: the nearest-anchor search keeps the weights it was built with, and a bound
    built with c G would search with c w, the same neighbours."""
    out = copy.copy(bound)
    out.__dict__.pop("_plan", None)
    out.gains = bound.gains * c
    out.jump = bound.jump * c
    out.weights = bound.weights * c
    if bound.first_order is not None:
        out.first_order = {**bound.first_order, "M": bound.first_order["M"] * c}
    return out


def covers(bound: ErrorBound, X: np.ndarray, xs: np.ndarray, in_region: np.ndarray, future: np.ndarray,
           tol: float = COVER_TOL) -> np.ndarray:
    """Whether the bound covers the true future at each state, every part and every k at once.

    Args:
        bound (ErrorBound): the bound.
        X: (B, n) states.
        xs: (B, K+1, n) the model's predictions from them.
        in_region: (B,) bool, the backup's certified region at X.
        future: (B, K+1, p) the true futures on the bound's components.
        tol: rounding forgiven (m).

    Returns:
        (B,) bool: ||x_k - x_hat_k|| <= e_k, each group's norm within its part, and for a one-component group
        x_hat_k - x_k <= <name>_below and x_k - x_hat_k <= <name>_above, at every k.
    """
    e, info = bound.evaluate_np(X, xs, in_region)
    err = future - xs[:, :, list(bound.components)]  # (B, K+1, p): truth minus prediction
    ok = (np.linalg.norm(err, axis=-1) <= e + tol).all(axis=1)
    parts = info.get("parts", {})
    for g, cols in bound.groups.items():
        ok &= (np.linalg.norm(err[..., cols], axis=-1) <= parts[g] + tol).all(axis=1)
        if len(cols) == 1:
            d = err[..., cols[0]]
            ok &= (-d <= parts[f"{g}_below"] + tol).all(axis=1) & (d <= parts[f"{g}_above"] + tol).all(axis=1)
    return ok


def pac_scale(bound: ErrorBound, X: np.ndarray, xs: np.ndarray, in_region: np.ndarray, future: np.ndarray,
              rel_tol: float = 1e-3, chunk: int = 512) -> tuple[float, int]:
    """The least scale c (to `rel_tol`, rounded up) at which `scaled_bound(bound, c)` covers every sample.

    Args:
        bound (ErrorBound): the bound.
        X: (N, n) the samples.
        xs: (N, K+1, n) the model's predictions from them.
        in_region: (N,) bool, the backup's certified region at X.
        future: (N, K+1, p) their true futures on the bound's components.
        rel_tol: relative precision of c.
        chunk: states per evaluation.

    Returns:
        (c, evaluations of the bound on the samples, in units of N).

    Raises:
        ValueError: a sample not covered at c = 2^40 (a non-finite or absurd future).
    """
    def uncovered(idx: np.ndarray, c: float) -> np.ndarray:
        b = scaled_bound(bound, c)
        out = np.empty(idx.size, dtype=bool)
        for s in range(0, idx.size, chunk):
            i = idx[s:s + chunk]
            out[s:s + i.size] = ~covers(b, X[i], xs[i], in_region[i], future[i])
        return idx[out]

    work = 0.0
    N = X.shape[0]
    active = np.arange(N)
    hi = 1.0
    miss = uncovered(active, hi)
    work += 1
    while miss.size:  # grow: only the states missed at hi can need more
        if hi > 2.0**40:
            raise ValueError(f"bound.pac_check: {miss.size} sampled states are not covered at any scale "
                             f"(e.g. {np.array2string(X[miss[0]], precision=4)})")
        hi *= 2.0
        work += miss.size / N
        miss = uncovered(miss, hi)
    lo = 0.0
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        miss = uncovered(active, mid)
        work += active.size / N
        if miss.size:  # the maximum lies above mid, among the states missed there
            lo, active = mid, miss
        else:
            hi = mid
    return hi, int(np.ceil(work))


def pac_check(bound: ErrorBound, predict: Callable[[np.ndarray], np.ndarray],
              in_region: Callable[[np.ndarray], np.ndarray], futures: Callable[[np.ndarray], np.ndarray],
              lo: np.ndarray, hi: np.ndarray, eps: float = 1e-3, beta: float = 1e-6,
              samples: int | None = None, seed: int = 0, rel_tol: float = 1e-3, chunk: int = 512,
              progress: bool = False, periods: dict[int, float] | None = None) -> dict:
    """The PAC check of the module docstring, on states uniform on the box [lo, hi].

    Args:
        bound (ErrorBound): the bound as built.
        predict: (B, n) states -> (B, K+1, n) the model's predictions.
        in_region: (B, n) -> (B,) bool, the backup's certified region.
        futures: (B, n) -> (B, K+1, p) the true futures on the bound's components (the simulated flow).
        lo: (n,) the box's lower corner, finite.
        hi: (n,) its upper corner, >= lo.
        eps: the violation probability.
        beta: the confidence parameter (1 - confidence).
        samples: N (default and least: `kcbf.bounds.pac.scenario_sample_size`).
        seed: the samples' seed (draw them independently of everything the bound was built from).
        rel_tol: as `pac_scale`.
        chunk: as `pac_scale`.
        progress: a progress bar over the samples' simulation.
        periods: {coordinate: period} of the periodic coordinates (the box spans at most one period of
            each): `ErrorBound.kinds_np` then takes a state inside modulo the period.

    Returns:
        {"scale": max(c*, 1), "needed": c*, "box": (lo, hi), "assumptions": plain values for the checkpoint}.

    Raises:
        ValueError: a bad box, too few samples for eps at beta, a non-finite simulated future.
    """
    lo, hi = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (lo, hi))
    n = bound.anchors.shape[1]
    if lo.shape != (n,) or hi.shape != (n,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()
                                                  and (lo <= hi).all()):
        raise ValueError(f"bound.pac_check.box: needs finite lo <= hi in each of the {n} state coordinates")
    n_min = scenario_sample_size(eps, beta)
    N = n_min if samples is None else int(samples)
    if N < n_min:
        raise ValueError(f"bound.pac_check.samples: {N} < {n_min}, the least that gives eps={eps:g} at "
                         f"beta={beta:g}")
    t0 = time.perf_counter()
    X = sample_uniform(lo, hi, N, seed)
    fut = np.empty((N, bound.K + 1, len(bound.components)))
    xs = np.empty((N, bound.K + 1, n))
    with tqdm(total=N, desc="bound.pac_check", unit="state", disable=not progress, leave=False) as bar:
        for s in range(0, N, chunk):
            x = X[s:s + chunk]
            fut[s:s + x.shape[0]] = futures(x)
            xs[s:s + x.shape[0]] = predict(x)
            bar.update(x.shape[0])
    bad = ~np.isfinite(fut.reshape(N, -1)).all(axis=1)
    if bad.any():
        raise ValueError(f"bound.pac_check: the simulated flow is not finite at {int(bad.sum())} of the {N} "
                         f"sampled states (e.g. {np.array2string(X[np.flatnonzero(bad)[0]], precision=4)}); "
                         f"narrow bound.pac_check.box")
    reg = np.asarray(in_region(X), dtype=bool)
    t_sim = time.perf_counter() - t0
    needed, evaluations = pac_scale(bound, X, xs, reg, fut, rel_tol=rel_tol, chunk=chunk)
    scale = max(needed, 1.0)
    assumptions = {
        "source": "scenario approach, one-dimensional maximum, on the whole bound (kcbf.bounds.pac_check)",
        "eps": float(eps),
        "beta": float(beta),
        "n_samples": int(N),
        "distribution": "uniform on the box " + box_text(lo, hi),
        "box": {"lo": lo.tolist(), "hi": hi.tolist()},
        "periods": {str(int(j)): float(P) for j, P in sorted((periods or {}).items()) if P > 0},
        "statistic": "the least scale of the worst-case terms (gains, jump, first-order remainder) at which "
                     "every part of the bound covers the true future at every k",
        "needed": float(needed),
        "scale": float(scale),
        "in_region_share": float(reg.mean()),
        "seed": int(seed),
        "time_s": time.perf_counter() - t0,
        "time_simulation_s": t_sim,
        "evaluations": evaluations,
    }
    return {"scale": scale, "needed": needed, "box": (lo, hi), "assumptions": assumptions}


def checked_bound(bound: ErrorBound, result: dict) -> ErrorBound:
    """The bound kcbf keeps after `pac_check` (or `combine_checks`): worst-case terms times result["scale"]
    (>= 1), the box or boxes (`ErrorBound.pac_box`) and the record (assumptions["pac_check"]); `kinds_np`
    then says "pac" inside a box. The same object a checkpoint gives back: the search keeps the weights the
    samples were scored with."""
    scale = float(result["scale"])
    out = scaled_bound(bound, scale)
    if scale != 1.0:  # as `ErrorBound.__init__` derives them from the scaled gains
        w = out.gains[-1].copy() if out.dcoords else np.zeros(0)
        w[~(w > 0)] = 1e-12
        out.weights = w
        if out.search_weights is None:
            out.search_weights = bound._search_w.copy()
    if "boxes" in result:  # several boxes: lo, hi (m, n)
        lo, hi = (np.array([b[i] for b in result["boxes"]], dtype=np.float64) for i in (0, 1))
    else:
        lo, hi = (np.array(a, dtype=np.float64) for a in result["box"])
    out.pac_box = (lo, hi)
    out.assumptions = {**bound.assumptions, "pac_check": dict(result["assumptions"])}
    out.best_kind = strongest(bound.kind, "pac")
    out._pac_periods = {int(j): float(P) for j, P in result["assumptions"].get("periods", {}).items()}
    return out


def pac_check_controller(ctrl: Controller, options: dict, seed: int = 0, progress: bool = False) -> dict:
    """`pac_check` of a controller's bound with the options of `bound.pac_check`: the box {coordinate: [lo,
    hi]} or a list of them (`boxes`; the other coordinates: the anchors' bounding box,
    `kcbf.bounds.pac.sampling_box`), eps, beta, samples, seed (default: the run's seed + 104729, so the
    samples are not the data's; box i draws with seed + i), rel_tol, chunk. The truth: the backup's sampled
    flow (`kcbf.bounds.pac.true_futures`, the system's step, pi held every ts).

    Returns:
        The `pac_check` result, or for several boxes `combine_checks` of one per box;
        `checked_bound(ctrl.bound, result)` is the bound to keep.

    Raises:
        ValueError: an unknown option (naming `bound.pac_check.<key>`), a coordinate out of range, or what
            `pac_check` refuses.
    """
    from kcbf.bounds.pac import sampling_box, true_futures

    bound, n = ctrl.bound, ctrl.n
    opts = check_options(options, n)
    periods = {int(j): float(P) for j, P in dict(getattr(ctrl.system, "periodic_coords", {})).items()}
    comps, K = tuple(bound.components), ctrl.K
    seed0 = seed + 104729 if opts["seed"] is None else opts["seed"]

    def predict(x):
        return ctrl.step_quantities(x, np.zeros((x.shape[0], n, 1)))[0]

    def futures(x):
        return true_futures(ctrl.backup, x, ctrl.ts, ctrl.Ts, K, comps, chunk=x.shape[0])

    results = []
    for i, box in enumerate(opts["boxes"]):
        lo, hi = sampling_box(bound.anchors, periods, box)
        results.append(pac_check(bound, predict, ctrl.certified_region_np, futures, lo, hi, eps=opts["eps"],
                                 beta=opts["beta"], samples=opts["samples"], seed=seed0 + i,
                                 rel_tol=opts["rel_tol"], chunk=opts["chunk"], progress=progress,
                                 periods=periods))
    return results[0] if len(results) == 1 else combine_checks(results)


def combine_checks(results: list[dict]) -> dict:
    """Several boxes' `pac_check` results (the same bound, eps and beta) as one: the bound kept is scaled by
    the largest scale any box needs (>= 1). Covering grows with the scale, so each box's statement (fails
    with probability <= eps at a state uniform on that box) holds at the kept scale; all of them hold at
    once with confidence >= 1 - m beta (union bound over the m boxes).

    Returns:
        {"scale", "needed" (the largest), "boxes": [(lo, hi), ...], "assumptions": {"source", "eps", "beta",
        "confidence_all", "needed", "scale", "n_samples" (the least over the boxes, what each statement
        rests on), "checks": [each box's own record]}}.
    """
    eps = {r["assumptions"]["eps"] for r in results}
    beta = {r["assumptions"]["beta"] for r in results}
    if len(eps) != 1 or len(beta) != 1:
        raise ValueError("bound.pac_check: the boxes' checks must share eps and beta")
    needed = max(float(r["needed"]) for r in results)
    scale = max(needed, 1.0)
    (e,), (b,) = eps, beta
    checks = [dict(r["assumptions"]) for r in results]
    assumptions = {
        "source": checks[0]["source"] + f", on each of {len(results)} boxes",
        "eps": e,
        "beta": b,
        "confidence_all": 1.0 - len(results) * b,
        "n_samples": min(int(c["n_samples"]) for c in checks),
        "distribution": "; ".join(c["distribution"] for c in checks),
        "periods": checks[0]["periods"],
        "statistic": checks[0]["statistic"],
        "needed": needed,
        "scale": scale,
        "time_s": float(sum(c["time_s"] for c in checks)),
        "checks": checks,
    }
    boxes = [r["box"] for r in results]
    return {"scale": scale, "needed": needed, "boxes": boxes, "assumptions": assumptions}


def check_options(options, n: int | None = None) -> dict:
    """`bound.pac_check` checked, defaults filled: {"boxes": [{coordinate: (lo, hi)}, ...] (`box`, one, or
    `boxes`, a list), "eps", "beta", "samples" (None: the least; per box), "seed" (None: the run's + 104729),
    "rel_tol", "chunk"}; `n` the state dimension when known (the boxes' coordinates are then checked
    against it).

    Raises:
        ValueError: naming `bound.pac_check.<key>`: an unknown key, eps or beta outside (0, 1), fewer samples
            than eps at beta need, both box and boxes, a box entry that is not [lo, hi] with lo <= hi or not
            a coordinate (`bound.pac_check.boxes.<i>.<coordinate>` in a list), rel_tol outside (0, 1),
            chunk < 1.
    """
    if not hasattr(options, "items"):
        raise ValueError(f"bound.pac_check: must be null or a mapping, got {options!r}")
    opts = dict(options)
    unknown = sorted(set(opts) - set(PAC_CHECK_OPTIONS))
    if unknown:
        raise ValueError(f"bound.pac_check.{unknown[0]}: unknown option; known: "
                         f"{', '.join(PAC_CHECK_OPTIONS)}")

    def real(key, default):
        v = opts.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"bound.pac_check.{key}: must be a number, got {v!r}")
        return float(v)

    def whole(key, default):
        v = opts.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"bound.pac_check.{key}: must be an integer or null, got {v!r}")
        return int(v)

    out = {"eps": real("eps", 1e-3), "beta": real("beta", 1e-6), "rel_tol": real("rel_tol", 1e-3),
           "samples": whole("samples", None), "seed": whole("seed", None), "chunk": whole("chunk", 512)}
    for key in ("eps", "beta", "rel_tol"):
        if not 0 < out[key] < 1:
            raise ValueError(f"bound.pac_check.{key}: must lie in (0, 1), got {out[key]}")
    least = scenario_sample_size(out["eps"], out["beta"])
    if out["samples"] is not None and out["samples"] < least:
        raise ValueError(f"bound.pac_check.samples: must be null or >= {least} (ceil(ln beta / "
                         f"ln(1 - eps))), got {out['samples']}")
    if out["chunk"] is None or out["chunk"] < 1:
        raise ValueError(f"bound.pac_check.chunk: must be >= 1, got {out['chunk']}")
    if opts.get("boxes") is not None:
        if opts.get("box") is not None:
            raise ValueError("bound.pac_check.boxes: give box (one) or boxes (a list), not both")
        boxes = opts["boxes"]
        if isinstance(boxes, (str, bytes)) or not hasattr(boxes, "__len__") or hasattr(boxes, "items") \
                or not len(boxes):
            raise ValueError(f"bound.pac_check.boxes: must be a non-empty list of {{coordinate: [lo, hi]}}, "
                             f"got {boxes!r}")
        out["boxes"] = [_box(b, f"bound.pac_check.boxes.{i}", n) for i, b in enumerate(boxes)]
    else:
        out["boxes"] = [_box(opts.get("box") or {}, "bound.pac_check.box", n)]
    return out


def _box(box, key: str, n: int | None) -> dict[int, tuple[float, float]]:
    """One box of `bound.pac_check` checked: {coordinate: (lo, hi)} (refusals name `key`)."""
    if not hasattr(box, "items"):
        raise ValueError(f"{key}: must be {{coordinate: [lo, hi]}}, got {box!r}")
    out = {}
    for j, ab in box.items():
        field = f"{key}.{j}"
        if not str(j).isdigit() or (n is not None and int(j) >= n):
            raise ValueError(f"{field}: not a state coordinate" + (f" (0..{n - 1})" if n is not None else ""))
        ok = (hasattr(ab, "__len__") and len(ab) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in ab))
        if not ok or not float(ab[0]) <= float(ab[1]):
            raise ValueError(f"{field}: must be [lo, hi] with lo <= hi, got {ab!r}")
        out[int(j)] = (float(ab[0]), float(ab[1]))
    return out
