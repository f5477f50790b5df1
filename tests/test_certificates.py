"""Every certificate kind kcbf delivers (issue 15), against integrators independent of kcbf's simulator.

Systems and kinds: the Dubins car (certified: the brake-and-turn's hand-derived gains; pac), the point mass
of examples/point_mass (certified: kcbf's piecewise-affine certifier from its declarations; pac) and a linear
system whose clipped feedback saturates (certified, piecewise affine); all three also certified by kcbf's
interval certifier (`bound.certifier=interval`, kcbf/bounds/smooth.py: no derivation, no declaration).
For each, 2,000 hidden states: the bound must cover the true backup flow jointly over k, on every state for
certified, on all but eps of them for pac (0 observed). The certified gains must cover the true difference
quotients, not be absurdly larger (the ratio is checked), and shrunk by 20% they must undercover somewhere:
the check is not vacuous.

Tolerances: 1e-12 m where the integrator agrees with the simulator to rounding (Dubins DOP853 at 1e-11,
point-mass closed form); 1e-9 m for the linear system, whose certificate is for kcbf's RK4 step and whose
truth is the exact zero-order hold (matrix exponential): they differ by O(ts^5) ~ 1e-11 per inner step.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _helpers import small_cfg
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from kcbf import pipeline
from kcbf.backup import BrakeAndTurn, LinearFeedback
from kcbf.bounds.build import build_error_bound
from kcbf.bounds.pac import scenario_sample_size
from kcbf.data import collect_backup_data
from kcbf.dictionaries import dubins_dictionary
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.systems import DubinsCar, LinearSystem, SE2Symmetry

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "point_mass"
K, TS, TS_INNER = 16, 0.1, 0.02
N_INNER = 5
N_HIDDEN = 2000
EPS = 1e-3  # the default bound.pac.eps
DUBINS_LO, DUBINS_HI = [-1.6, -1.0, 0.0, 0.0], [1.6, 1.0, 0.15, 2 * math.pi]
PM_LO, PM_HI = [-1.5, -1.0, -0.5, -0.5], [1.5, 1.0, 0.5, 0.5]
LIN_F, LIN_G, LIN_GAIN, LIN_UMAX = ((0.0, 1.0), (-1.0, -0.5)), ((0.0,), (1.0,)), [[1.0, 1.0]], 0.3
LIN_LO, LIN_HI = [-1.0, -1.0], [1.0, 1.0]
TOL = {"dubins": 1e-12, "point_mass": 1e-12, "linear": 1e-9}
PAC_TEST = {"pilot": 300}  # a smaller pilot than the default 1,000: it shapes the gains, N carries the claim
INTERVAL_TEST = {"cells": 2048}  # half the default bound.interval.cells (Dubins jump: 2 G h + the true one)


# ---------------------------------------------------------------------------------- independent truths
def dubins_truth(x0: np.ndarray, v_max=0.15, a_max=0.1, r_max=math.pi) -> np.ndarray:
    """Brake-and-turn by scipy's DOP853 (rtol = atol = 1e-11) on every inner step with u held, then the
    speed clip and the stop rule: (B, 4) -> (B, K+1, 4)."""
    x = np.array(x0, dtype=np.float64)
    B, out = x.shape[0], [x.copy()]
    tol = TS_INNER * a_max / 2
    for _ in range(K):
        for _ in range(N_INNER):
            a, r = -a_max * np.sign(x[:, 2]), np.abs(x[:, 2]) * (r_max / v_max)

            def rhs(_t, y, a=a, r=r):
                y = y.reshape(B, 4)
                return np.stack((y[:, 2] * np.cos(y[:, 3]), y[:, 2] * np.sin(y[:, 3]), a, r), axis=1).ravel()

            sol = solve_ivp(rhs, (0.0, TS_INNER), x.ravel(), method="DOP853", rtol=1e-11, atol=1e-11)
            assert sol.success
            x = sol.y[:, -1].reshape(B, 4).copy()
            x[:, 2] = np.clip(x[:, 2], -v_max, v_max)
            x[:, 2] = np.where(np.abs(x[:, 2]) <= tol * (1 + 1e-9), 0.0, x[:, 2])
        out.append(x.copy())
    return np.stack(out, axis=1)


def point_mass_truth(x0: np.ndarray, a_max=1.0, v_scale=0.1) -> np.ndarray:
    """The double integrator's closed form per inner step, a = -a_max clip(v / v_scale) held:
    p += v ts + a ts^2 / 2, v += a ts. (B, 4) -> (B, K+1, 4)."""
    x = np.array(x0, dtype=np.float64)
    out = [x.copy()]
    for _ in range(K):
        for _ in range(N_INNER):
            a = -a_max * np.clip(x[:, 2:] / v_scale, -1.0, 1.0)
            p = x[:, :2] + x[:, 2:] * TS_INNER + a * TS_INNER**2 / 2
            x = np.concatenate((p, x[:, 2:] + a * TS_INNER), axis=1)
        out.append(x.copy())
    return np.stack(out, axis=1)


def linear_truth(x0: np.ndarray) -> np.ndarray:
    """The exact zero-order hold of x' = F x + G u, u = clip(-K x) held (expm of the augmented matrix):
    (B, 2) -> (B, K+1, 2)."""
    F, G, gain = np.array(LIN_F), np.array(LIN_G), np.array(LIN_GAIN)
    M = expm(np.block([[F, G], [np.zeros((1, 3))]]) * TS_INNER)
    E, Gam = M[:2, :2], M[:2, 2:]
    x = np.array(x0, dtype=np.float64)
    out = [x.copy()]
    for _ in range(K):
        for _ in range(N_INNER):
            u = np.clip(-x @ gain.T, -LIN_UMAX, LIN_UMAX)
            x = x @ E.T + u @ Gam.T
        out.append(x.copy())
    return np.stack(out, axis=1)


TRUTH = {"dubins": dubins_truth, "point_mass": point_mass_truth, "linear": linear_truth}


def _uniform(lo, hi, n: int, seed: int) -> np.ndarray:
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, lo.size))


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def dubins():
    car = DubinsCar()
    policy = BrakeAndTurn(car)
    data = collect_backup_data(car, policy, DUBINS_LO, DUBINS_HI, 300, 33, Ts=TS, ts=TS_INNER, seed=0,
                               progress=False)
    d = dubins_dictionary()
    X, Xp = data.pairs()
    A = fit_edmd(d.forward_np(X), d.forward_np(Xp), ridge=1e-9, increment=True, fixed_rows={0: np.eye(21)[0]})
    model = KoopmanModel(d, torch.from_numpy(A), K)
    sym = SE2Symmetry(4, (0, 1), heading=3)
    bounds = {kind: build_error_bound(model, data, policy, sym, ts=TS_INNER, prop2=False, gains=g,
                                      pac=PAC_TEST) for kind, g in (("certified", "auto"), ("pac", "pac"))}
    t0 = time.perf_counter()
    bounds["interval"] = build_error_bound(model, data, policy, sym, ts=TS_INNER, prop2=False,
                                           gains="certified", certifier="interval", interval=INTERVAL_TEST)
    print(f"dubins: interval certificate in {time.perf_counter() - t0:.1f} s")
    return {"policy": policy, "model": model, "bounds": bounds, "lo": DUBINS_LO, "hi": DUBINS_HI}


def _fitted(system, backup, lo, hi, n_traj: int, *overrides: str, gains=("auto", "pac", "interval")) -> dict:
    """The pipeline's fit (monomial dictionary) with bound.gains=auto (certified here), pac, and certified by
    the interval certifier (bound.certifier=interval)."""
    data = collect_backup_data(system, backup, lo, hi, n_traj, 33, TS, TS_INNER, seed=0, progress=False)
    bounds, model = {}, None
    for g in gains:
        how = ("bound.gains=certified", "bound.certifier=interval") if g == "interval" else (
            f"bound.gains={g}",)
        cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", *how,
                        "bound.pac.pilot=300", *overrides)
        ctrl = pipeline.fit_controller(cfg, system, backup, data)
        bounds["certified" if g == "auto" else g] = ctrl.bound
        model = ctrl.model
    assert all(b.kind == ("certified" if kind == "interval" else kind) for kind, b in bounds.items())
    return {"policy": backup, "model": model, "bounds": bounds, "lo": lo, "hi": hi}


@pytest.fixture(scope="module")
def point_mass():
    if str(EXAMPLE) not in sys.path:
        sys.path.insert(0, str(EXAMPLE))
    from point_mass import Brake, PointMass

    system = PointMass()
    return _fitted(system, Brake(system), PM_LO, PM_HI, 200, "dictionary.poly_coords=[2,3]")


@pytest.fixture(scope="module")
def linear():
    system = LinearSystem(F=LIN_F, G=LIN_G, u_max=LIN_UMAX)
    return _fitted(system, LinearFeedback(system, gain=LIN_GAIN), LIN_LO, LIN_HI, 200,
                   gains=("auto", "interval"))


# ------------------------------------------------------------------------------------------- coverage
@pytest.mark.parametrize("system, kind", [("dubins", "certified"), ("dubins", "pac"), ("dubins", "interval"),
                                          ("point_mass", "certified"), ("point_mass", "pac"),
                                          ("point_mass", "interval"), ("linear", "certified"),
                                          ("linear", "interval")])
def test_bound_covers_the_true_backup_flow(request, system, kind):
    """2,000 hidden states, fresh seeds: certified, the box the data were drawn from; pac, the stated
    distribution (uniform on the box its assumptions record). Jointly over k = 0..K."""
    s = request.getfixturevalue(system)
    bound, model, policy = s["bounds"][kind], s["model"], s["policy"]
    if kind == "pac":
        box = bound.assumptions["box"]
        x = _uniform(box["lo"], box["hi"], N_HIDDEN, seed=2024)
    else:
        x = _uniform(s["lo"], s["hi"], N_HIDDEN, seed=2025)
    truth = TRUTH[system](x)
    xs, _ = model.predict_np(x)
    e, info = bound.evaluate_np(x, xs, policy.certified_region_np(x))
    comps = list(bound.components)
    err = np.linalg.norm(truth[..., comps] - xs[..., comps], axis=-1)
    missed = ~(e >= err - TOL[system]).all(axis=1)
    finite = np.isfinite(e[:, -1])
    assert finite.mean() > 0.95, f"{system}/{kind}: only {finite.mean():.1%} of the states certified"
    if kind != "pac":
        assert not missed.any(), f"{system}/{kind}: {missed.sum()} of {N_HIDDEN} states not covered"
    else:
        assert missed.sum() <= math.floor(EPS * N_HIDDEN), f"{system}/pac: {missed.sum()} misses"
        assert missed.sum() == 0  # measured: none
        # the pac event itself: every candidate's flow term holds at the fresh states (not only the minimum)
        res, dist = bound.candidate_flow_terms(x, truth[..., comps])
        fails = (res > dist @ bound.gains.T + bound.jump + TOL[system]).any(axis=(1, 2))
        assert fails.sum() <= math.floor(EPS * N_HIDDEN) and fails.sum() == 0
    err_K = float(np.median(err[finite, -1]))
    print(f"{system}/{kind}: median bound at K {np.median(e[finite, -1]):.3g} m, model error {err_K:.3g} m, "
          f"{finite.mean():.1%} certified")
    # usable (measured medians at k = K: Dubins 0.35 / 0.32 / 0.24 mm (certified / pac / interval), point mass
    # 20 mm (model error 2.6 mm, anchors ~1 cm apart in v), linear 45 mm (the cubic lift of a saturating loop
    # errs by 23 mm))
    assert np.median(e[finite, -1]) < {"dubins": 2e-3, "point_mass": 0.05, "linear": 0.1}[system]


def test_pac_records_its_statement():
    """The sample count is the scenario approach's least N, and the statement is what a checkpoint keeps."""
    assert scenario_sample_size(1e-3, 1e-6) == 13809
    assert (1 - 1e-3) ** 13809 <= 1e-6 < (1 - 1e-3) ** 13808
    with pytest.raises(ValueError, match="bound.pac"):
        scenario_sample_size(0.0, 1e-6)


def test_pac_assumptions_name_the_distribution_and_sample_count(point_mass):
    a = point_mass["bounds"]["pac"].assumptions
    assert a["gains"] == "pac" and a["eps"] == EPS and a["beta"] == 1e-6 and a["n_samples"] == 13809
    assert a["distribution"].startswith("uniform on the box") and a["ts"] == TS_INNER and a["Ts"] == TS
    assert len(a["box"]["lo"]) == 4 and "model" in a and a["ratio"] > 0


# ------------------------------------------------------------------------------- the certified constants
def _certified_box(s: dict, bound) -> tuple[list, list]:
    """The data box intersected with the bound's region box (where a piecewise-affine certificate holds)."""
    lo, hi = np.array(s["lo"], dtype=np.float64), np.array(s["hi"], dtype=np.float64)
    if bound.region_box is not None:
        lo, hi = np.maximum(lo, bound.region_box[0]), np.minimum(hi, bound.region_box[1])
    return lo.tolist(), hi.tolist()


def _quotient_pairs(system: str, lo, hi, coord: int, n: int, seed: int, delta=(0.005, 0.02)):
    """n pairs (x, y) in the box differing only in `coord` by |d| in `delta` (both inside the box)."""
    rng = np.random.default_rng(seed)
    x = _uniform(lo, hi, n, seed)
    d = rng.uniform(*delta, n) * rng.choice((-1.0, 1.0), n)
    y = x.copy()
    y[:, coord] = np.clip(x[:, coord] + d, lo[coord], hi[coord])
    return x, y, y[:, coord] - x[:, coord]


@pytest.mark.parametrize("system, kind, ceiling", [
    ("dubins", "certified", 1.5), ("point_mass", "certified", 1.02), ("linear", "certified", 1.6),
    ("dubins", "interval", 1.25), ("point_mass", "interval", 1.07), ("linear", "interval", 3.5)])
def test_certified_gains_cover_quotients_and_shrunk_ones_do_not(request, system, kind, ceiling):
    """For each distance coordinate j, 1,500 pairs differing in j alone (|d| in [5, 20] mm or m/s: the gain
    term dominates the jump): ||Phi_k(y) - Phi_k(x)|| <= G_kj |d| + jump_k for all of them; with 0.8 G some
    pair violates it; and G / (largest sampled quotient) is >= 1 and <= `ceiling` at every k >= 1
    (measured: certified, Dubins 1.11-1.41, point mass 1.000, linear 1.00-1.28; interval, see
    docs/certificate.md)."""
    s = request.getfixturevalue(system)
    bound = s["bounds"][kind]
    comps, tol = list(bound.components), TOL[system]
    lo, hi = _certified_box(s, bound)
    for col, j in enumerate(bound.dcoords):
        x, y, d = _quotient_pairs(system, lo, hi, j, 1500, seed=77 + j)
        diff = np.linalg.norm(TRUTH[system](y)[..., comps] - TRUTH[system](x)[..., comps], axis=-1)
        G = bound.gains[:, col]
        assert (diff <= np.abs(d)[:, None] * G + bound.jump + tol).all()
        assert (diff > np.abs(d)[:, None] * (0.8 * G) + bound.jump + tol).any(), "a 20% smaller gain passes"
        q = ((diff - bound.jump) / np.abs(d)[:, None]).max(axis=0)[1:]
        ratio = G[1:] / q
        print(f"{system}/{kind} x{j}: certified / sampled quotient at k = 1..K: "
              f"{np.round(ratio, 3).tolist()}")
        assert ratio.min() >= 1 - 1e-9 and ratio.max() <= ceiling, f"{system} x{j}: ratio {ratio.round(3)}"


@pytest.mark.parametrize("system, kind", [(s, k) for s in ("dubins", "point_mass", "linear")
                                          for k in ("certified", "interval")])
def test_certified_gains_cover_pairs_differing_in_every_distance_coordinate(request, system, kind):
    """The bound's flow term sum_j G_kj |x_j - y_j| + jump_k for pairs that differ in all distance
    coordinates at once (the staircase argument of kcbf/bounds/pwa.py), 1,500 pairs."""
    s = request.getfixturevalue(system)
    bound = s["bounds"][kind]
    comps, dc = list(bound.components), list(bound.dcoords)
    lo, hi = (np.asarray(a) for a in _certified_box(s, bound))
    rng = np.random.default_rng(5)
    x = _uniform(lo, hi, 1500, 6)
    y = x.copy()
    y[:, dc] = np.clip(x[:, dc] + rng.uniform(-0.05, 0.05, (1500, len(dc))) * (hi - lo)[dc], lo[dc], hi[dc])
    diff = np.linalg.norm(TRUTH[system](y)[..., comps] - TRUTH[system](x)[..., comps], axis=-1)
    flow = np.abs(y[:, dc] - x[:, dc]) @ bound.gains.T + bound.jump
    assert (diff <= flow + TOL[system]).all()


def test_dubins_pac_gains_near_the_certified_ones_and_cover_fresh_quotients(dubins):
    """The Dubins car keeps its certified gains under bound.gains=auto; its pac gains (bound.gains=pac) are
    measured at 0.68-0.92 x the certified ones (never above 1.1 x), and they cover difference quotients of
    2,000 fresh pairs from the pac distribution (|d| <= 1 mm/s in v) up to eps."""
    cert, pac = dubins["bounds"]["certified"], dubins["bounds"]["pac"]
    ratio = pac.gains[1:, 0] / cert.gains[1:, 0]
    assert 0.5 < ratio.min() and ratio.max() < 1.1, ratio.round(3)
    box = pac.assumptions["box"]
    lo, hi = np.asarray(box["lo"]), np.asarray(box["hi"])
    x, y, d = _quotient_pairs("dubins", lo, hi, 2, N_HIDDEN, seed=99, delta=(0.0, 1e-3))
    diff = np.linalg.norm(dubins_truth(y)[..., :2] - dubins_truth(x)[..., :2], axis=-1)
    fails = (diff > np.abs(d)[:, None] * pac.gains[:, 0] + pac.jump + TOL["dubins"]).any(axis=1)
    assert fails.sum() <= math.floor(EPS * N_HIDDEN) and fails.sum() == 0


def test_auto_gives_the_dubins_car_its_own_certified_gains(dubins):
    """bound.gains=auto (the default) = the policy's flow_gain: the paper experiments' gains, unchanged."""
    policy, cert = dubins["policy"], dubins["bounds"]["certified"]
    times = torch.arange(K + 1, dtype=torch.float64) * TS
    G, jump = policy.flow_gain(times, (2,), (0, 1), ts=TS_INNER)
    np.testing.assert_array_equal(cert.gains, G.numpy())
    np.testing.assert_array_equal(cert.jump, jump.numpy())
    assert cert.region_box is None and cert.search_weights is None
    assert cert.assumptions["source"].startswith("BrakeAndTurn.flow_gain")


# ----------------------------------------------------------------- the interval certifier against the others
def test_interval_gains_near_the_hand_derived_dubins_gains(dubins):
    """No derivation: the interval certifier's Dubins gains are within 1.5 x BrakeAndTurn.flow_gain at every
    k (measured 0.76-1.03 with 2,048 cells), its jump within 1.5 x the hand-derived 4 a_max ts^2 (measured
    1.2 x with 2,048 cells, 0.44 x with the default 4,096: it is ~2 G h + the true one), and the median bound
    at K within 1.5 x the hand-derived one; its assumptions name the step map it certified."""
    cert, auto = dubins["bounds"]["interval"], dubins["bounds"]["certified"]
    ratio = cert.gains[1:, 0] / auto.gains[1:, 0]
    print(f"dubins: interval / hand-derived gain at k = 1..K: {np.round(ratio, 3).tolist()}; jump "
          f"{cert.jump.max():.3g} vs {auto.jump.max():.3g} m")
    assert ratio.max() <= 1.5 and cert.jump.max() <= 1.5 * auto.jump.max()
    a = cert.assumptions
    assert a["gains"] == "certified" and a["source"].startswith("interval certifier")
    assert "DubinsCar.step" in a["inner_step"] and "BrakeAndTurn.snap" in a["model"] and "rounding" in a
    x = _uniform(DUBINS_LO, DUBINS_HI, 500, seed=31)
    xs, _ = dubins["model"].predict_np(x)
    inside = dubins["policy"].certified_region_np(x)
    med = {name: np.nanmedian(np.where(np.isfinite(e := b.evaluate_np(x, xs, inside)[0][:, -1]), e, np.nan))
           for name, b in (("interval", cert), ("hand", auto))}
    print(f"dubins: median bound at K, interval {med['interval']:.3g} m, hand-derived {med['hand']:.3g} m")
    assert med["interval"] <= 1.5 * med["hand"]


@pytest.mark.parametrize("system, ceiling", [("point_mass", 1.06), ("linear", 3.0)])
def test_interval_gains_against_the_piecewise_affine_ones(request, system, ceiling):
    """Both certify the same RK4 loop from nothing the user derived: the interval gains over the pwa ones are
    measured at 1.05 for the point mass (the margin rho) and 1.05-2.7 for the linear system (the interval
    Jacobian products of cells that straddle the clip wrap, where pwa keeps the pieces apart); no jump."""
    s = request.getfixturevalue(system)
    ratio = s["bounds"]["interval"].gains[1:] / s["bounds"]["certified"].gains[1:]
    print(f"{system}: interval / pwa gains at k = 1..K: {np.round(ratio.max(axis=1), 3).tolist()}")
    assert ratio.max() <= ceiling and (s["bounds"]["interval"].jump == 0).all()


@pytest.mark.slow
def test_interval_gains_at_the_default_cells_beat_the_hand_derived_bound(dubins):
    """bound.interval defaults (4,096 cells): jump 0.07 mm (< 4 a_max ts^2 = 0.16 mm), median bound at K
    0.24 mm against 0.35 mm (measured, docs/certificate.md); ~25-60 s on the 2-core VM."""
    car, auto = dubins["policy"], dubins["bounds"]["certified"]
    data = collect_backup_data(car.system, car, DUBINS_LO, DUBINS_HI, 300, 33, Ts=TS, ts=TS_INNER, seed=0,
                               progress=False)
    cert = build_error_bound(dubins["model"], data, car, SE2Symmetry(4, (0, 1), heading=3), ts=TS_INNER,
                             prop2=False, gains="certified", certifier="interval")
    assert cert.jump.max() < auto.jump.max() and (cert.gains[1:, 0] <= 1.05 * auto.gains[1:, 0]).all()
    x = _uniform(DUBINS_LO, DUBINS_HI, N_HIDDEN, seed=2025)
    xs, _ = dubins["model"].predict_np(x)
    truth = dubins_truth(x)
    err = np.linalg.norm(truth[..., :2] - xs[..., :2], axis=-1)
    e, _ = cert.evaluate_np(x, xs, car.certified_region_np(x))
    assert (e >= err - TOL["dubins"]).all()
    finite = np.isfinite(e[:, -1])
    assert np.median(e[finite, -1]) < np.median(auto.evaluate_np(x, xs, car.certified_region_np(x))[0][:, -1])
