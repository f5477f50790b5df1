"""Fast paths of the landing filter step against independent computations: `YawFrameModel.predict_rows_np`
(position rows of the sensitivities times [g, f], one GEMM) against torch autograd of the world-frame map
written here, its finiteness flag against `predict_np`'s (a pole of the 51-function dictionary, an overflow),
the quadrotor dictionary's numpy plan against its torch path and autograd, the gated weights against torch,
the conformal regions and ridge margins against a loop written here, the filter's batched rows against its
per-agent `ground_rows` / `pair_rows`, and the filter on `KoopmanPredictor.rows` against the same filter on
the predictor's full prediction (every option: ground, torque weight, drop_redundant, drift, inactive
agents, fallbacks). Small models built here (K = 10), float64, explicit tolerances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _helpers import quad_starts

from kcbf.backup import HoverPD
from kcbf.bounds.conformal import ConformalMargin
from kcbf.bounds.error_bound import ErrorBound
from kcbf.data.landing import rollout_np
from kcbf.dictionaries import GatedDictionary, quadrotor_dictionary
from kcbf.export import Controller
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.frame import YawFrameModel
from kcbf.safety.filter import box_redundant, normalise_rows
from kcbf.safety.landing import RADII, KoopmanPredictor, LandingCBFFilter
from kcbf.sim.landing import hover_starts
from kcbf.systems import Quadrotor

TS, TS_INNER, K = 0.01, 1e-3, 10
POS = [0, 1, 2]


@pytest.fixture(scope="module")
def world():
    system = Quadrotor(ground_effect=False)
    return system, HoverPD(system, land_altitude=None)


def _states(rng, B, z=(0.3, 1.2), psi=1.0):
    """Backup starts (`quad_starts`), by default yawed up to +-1 rad, 0.3-1.2 m up."""
    return quad_starts(rng, B, z, psi)


@pytest.fixture(scope="module")
def model47(world):
    """EDMD of the 47 functions on 120 hover-PD backups of 0.1 s (|psi| < 0.05), in the yaw frame."""
    system, backup = world
    tr = rollout_np(system, backup, _states(np.random.default_rng(0), 120, psi=0.05), TS_INNER, TS, K + 1)
    d = quadrotor_dictionary(47)
    Z, Zp = d.forward_np(tr[:, :-1].reshape(-1, 16)), d.forward_np(tr[:, 1:].reshape(-1, 16))
    A = fit_edmd(Z, Zp, ridge=1e-6, fixed_rows={0: np.eye(47)[0]})
    return YawFrameModel(KoopmanModel(d, torch.from_numpy(A), K))


@pytest.fixture(scope="module")
def gated51():
    """A gated 51-function model (two blocks blended at z = 0.5) with a random near-identity A."""
    g = GatedDictionary(quadrotor_dictionary(51), 2, [0.5], 0.05)
    A = np.eye(g.D) + 0.003 * np.random.default_rng(1).normal(size=(g.D, g.D))
    return YawFrameModel(KoopmanModel(g, torch.from_numpy(A), K))


# ------------------------------------------------------------------------------------------- prediction
def _world_map(model: YawFrameModel, x: torch.Tensor) -> torch.Tensor:
    """x_hat_k(x) (B, K+1, 16) in torch, written out: canonical state, the wrapped model's torch features,
    C_x A^k, carried back (p_xy + Rz(psi) p~, Rz(psi) v~, psi + psi~)."""
    c, s = torch.cos(x[:, 5]), torch.sin(x[:, 5])
    v0, v1 = x[:, 6], x[:, 7]
    zero = torch.zeros_like(v0)
    cx = torch.stack([zero, zero, x[:, 2], x[:, 3], x[:, 4], zero, c * v0 + s * v1, -s * v0 + c * v1]
                     + [x[:, j] for j in range(8, 16)], 1)
    xt = torch.einsum("knd,bd->bkn", model.model.CA, model.model.dictionary(cx))
    c, s = c[:, None], s[:, None]
    p0, p1 = x[:, None, 0] + c * xt[..., 0] - s * xt[..., 1], x[:, None, 1] + s * xt[..., 0] + c * xt[..., 1]
    w0, w1 = c * xt[..., 6] - s * xt[..., 7], s * xt[..., 6] + c * xt[..., 7]
    cols = [p0, p1, xt[..., 2], xt[..., 3], xt[..., 4], x[:, None, 5] + xt[..., 5], w0, w1]
    return torch.stack(cols + [xt[..., j] for j in range(8, 16)], -1)


def _reference_rows(model, x, rows, right):
    """xs[:, :, rows] and d xs[:, :, rows] / dx along each column of right, by torch forward-mode autograd."""
    xt = torch.from_numpy(x)
    xs = _world_map(model, xt)[:, :, rows].numpy()
    def f(y):
        return _world_map(model, y)[:, :, rows]

    cols = [torch.from_numpy(np.ascontiguousarray(right[:, :, j])) for j in range(right.shape[2])]
    return xs, np.stack([torch.autograd.functional.jvp(f, xt, v)[1].numpy() for v in cols], -1)


def _close(a, b, tol, scale):
    """|a - b| <= tol * scale elementwise (scale broadcast)."""
    err = np.abs(np.asarray(a) - np.asarray(b))
    bad = err > tol * np.broadcast_to(scale, err.shape)
    assert not bad.any(), f"{bad.sum()} off: worst {err[bad].max():.3g}"


@pytest.mark.parametrize("which", ["model47", "gated51"])
@pytest.mark.parametrize("rows", [POS, [6, 2, 5, 9]], ids=["positions", "velocity_yaw_rate"])
def test_predicted_rows_are_the_autograd_sensitivities(which, rows, request):
    """predict_rows_np: xs[:, :, rows] and Q[:, :, rows] @ right equal torch autograd (forward mode) of the
    world-frame map to 1e-12 of each row's magnitude, at yaws up to 1 rad and across the gated blend."""
    model = request.getfixturevalue(which)
    rng = np.random.default_rng(2)
    x = _states(rng, 5, z=(0.42, 0.58))
    right = rng.normal(size=(5, 16, 5)) * np.r_[np.ones(12), 1e-3 * np.ones(4)][None, :, None]
    xs, S, finite = model.predict_rows_np(x, rows, right)
    xs_ref, S_ref = _reference_rows(model, x, rows, right)
    assert xs.shape == (5, K + 1, len(rows)) and S.shape == (5, K + 1, len(rows), 5) and finite.all()
    _close(xs, xs_ref, 1e-12, np.abs(xs_ref).max(1, keepdims=True) + 1e-9)
    _close(S, S_ref, 1e-12, np.abs(S_ref).max((1, 3), keepdims=True) + 1e-9)
    # and the full numpy prediction agrees
    xs_np, Q_np = model.predict_np(x)
    _close(xs, xs_np[:, :, rows], 1e-13, np.abs(xs_ref).max(1, keepdims=True) + 1e-9)
    _close(S, Q_np[:, :, rows] @ right[:, None], 1e-12, np.abs(S_ref).max((1, 3), keepdims=True) + 1e-9)


def test_finiteness_flag_is_predict_nps(gated51):
    """A pole of the ground-effect features (z = r/4) and an overflowing rotor speed make predict_np
    non-finite: predict_rows_np flags exactly those states and keeps the others' values."""
    x = _states(np.random.default_rng(3), 4)
    x[1, 2] = 0.025  # z = rotor_radius / 4
    x[3, 12] = 1e200
    with np.errstate(all="ignore"):
        xs_np, Q_np = gated51.predict_np(x)
    full_finite = np.isfinite(xs_np).all((1, 2)) & np.isfinite(Q_np).all((1, 2, 3))
    right = np.random.default_rng(4).normal(size=(4, 16, 3))
    with np.errstate(divide="ignore"):  # the pole itself (predict_np warns as well)
        xs, S, finite = gated51.predict_rows_np(x, POS, right)
    np.testing.assert_array_equal(finite, full_finite)
    np.testing.assert_array_equal(finite, [True, False, True, False])
    ok = finite
    _close(xs[ok], xs_np[ok][:, :, POS], 1e-13, np.abs(xs_np[ok][:, :, POS]).max() + 1e-9)
    ref = Q_np[ok][:, :, POS] @ right[ok][:, None]
    _close(S[ok], ref, 1e-12, np.abs(ref).max((1, 3), keepdims=True) + 1e-9)


@pytest.mark.parametrize("variant", [47, 51])
def test_quadrotor_dictionary_numpy_plan_is_the_torch_path(variant):
    """features_and_jacobian_np (one gather, kinds in place, terms summed into the used outputs) == torch
    forward and autograd of it, to 1e-12 of each row's magnitude, near the ground-effect pole too."""
    d = quadrotor_dictionary(variant)
    x = _states(np.random.default_rng(5), 6, z=(0.03, 1.0))
    x[0, 2] = 0.0251
    z, J = d.features_and_jacobian_np(x)
    xt = torch.from_numpy(x).requires_grad_(True)
    F = d.forward(xt)
    J_ref = torch.stack([torch.autograd.grad(F[:, i].sum(), xt, retain_graph=True)[0] for i in range(d.D)],
                        1)
    z_ref = F.detach().numpy()
    _close(z, z_ref, 1e-12, np.abs(z_ref).max(1, keepdims=True))
    _close(J, J_ref.numpy(), 1e-12, np.abs(J_ref.numpy()).max(2, keepdims=True) + 1e-12)
    F_ref = d._factor_values(torch.from_numpy(x), torch).numpy()
    np.testing.assert_array_equal(d._factor_values_np(x), F_ref)


def test_gated_weights_are_the_torch_weights():
    """weights_np (three blocks, overlapping blends) == the torch weights; dw == their autograd z slope."""
    base = quadrotor_dictionary(47)
    from kcbf.dictionaries import GatedDictionary

    g = GatedDictionary(base, 2, [0.3, 0.38], 0.05)
    x = _states(np.random.default_rng(6), 40, z=(0.2, 0.5))
    w, dw = g.weights_np(x)
    xt = torch.from_numpy(x).requires_grad_(True)
    wt = g.weights(xt)
    dw_ref = torch.stack([torch.autograd.grad(wt[:, p].sum(), xt, retain_graph=True)[0][:, 2]
                          for p in range(g.P)], 1)
    np.testing.assert_allclose(w, wt.detach().numpy(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(dw, dw_ref.numpy(), rtol=1e-12, atol=1e-12)
    assert (w > 0).sum(1).max() == 3  # the overlapping blends really are exercised


# ------------------------------------------------------------------------------------------- margins
def _margin(K1=K + 1, support=True):
    """Ridge-normalised conformal margins on three regions (first match wins; the last one is the rest)."""
    regions = [{"name": "pad", "box": {2: [0.0, 0.4], 8: [-0.3, 0.1]}},
               {"name": "low", "box": {2: [0.0, 0.6]}}, {"name": "rest", "box": {}}]
    k = np.arange(K1)
    sigma = np.stack([np.stack([a * (1 + k / K1)] * 3) for a in (0.001, 0.002, 0.003)])  # (3, 3, K+1)
    coords = np.array([2, 8])
    rng = np.random.default_rng(7)
    local = {"kind": "ridge", "mean": rng.normal(size=16) * 0.1, "scale": 0.5 + rng.uniform(size=16),
             "weights": rng.normal(size=(3, 5)) * 0.3, "log_range": np.array([[-1.0, 0.5]] * 3),
             "coords": coords}
    lo, hi = np.full(16, -1e3), np.full(16, 1e3)
    lo[8], hi[8] = -2.0, 2.0
    groups = {"xy": [0, 1], "z_below": {"components": [2], "side": "below"},
              "z_above": {"components": [2], "side": "above"}}
    return ConformalMargin(groups, regions, sigma, [1.5, 2.0, 2.5], [50, 50, 50], 0.9, local=local,
                           support=np.stack((lo, hi)) if support else None)


def test_margins_are_the_first_matching_regions_ridge_margins():
    """region_of and evaluate_np == a loop over states and regions written here: the first region whose box
    holds the state, q sigma exp(clip(w . [1, s, s^2])), +inf outside the support."""
    mg = _margin()
    x = _states(np.random.default_rng(8), 60, z=(0.0, 1.0))
    x[:, 8] = np.random.default_rng(9).uniform(-2.5, 0.5, 60)
    r, out = mg.region_of(x), mg.evaluate_np(x)
    lc = mg.local
    for b in range(60):
        want = -1
        if (x[b] >= mg.support[0]).all() and (x[b] <= mg.support[1]).all():
            for i, reg in enumerate(mg.regions):
                if all(lo <= x[b, c] <= hi for c, (lo, hi) in reg["box"].items()):
                    want = i
                    break
        assert r[b] == want
        if want < 0:
            assert np.isinf(out[b]).all()
            continue
        s = (x[b, lc["coords"]] - lc["mean"][lc["coords"]]) / lc["scale"][lc["coords"]]
        w = lc["weights"][want]
        logd = np.clip(w[0] + w[1:3] @ s + w[3:] @ (s * s), *lc["log_range"][want])
        np.testing.assert_allclose(out[b], mg.q[want] * mg.sigma[want].T * np.exp(logd), rtol=1e-14)
    assert {-1, 0, 1, 2} <= set(r.tolist())
    assert np.isinf(_margin(support=False).evaluate_np(x)).sum() == 0


# ------------------------------------------------------------------------------------------- filter
def _controller(world, model, starts, symmetry: str, gain: float, groups=None) -> Controller:
    """A controller on `model` whose bound's anchors are the backups from `starts` (constant gains)."""
    system, backup = world
    win = rollout_np(system, backup, starts, TS_INNER, TS, K + 1)
    sym = system.symmetry(symmetry)
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win),
                       torch.full((K + 1, len(sym.distance_coords)), gain, dtype=torch.float64),
                       torch.zeros(K + 1, dtype=torch.float64), False, backup.certified_region, groups=groups)
    return Controller(system, backup, model, bound, TS, TS_INNER, margin=_margin())


@pytest.fixture(scope="module")
def ctrl(world, model47):
    return _controller(world, model47, _states(np.random.default_rng(10), 6, psi=0.05), "translation_xy", 1.0)


@pytest.fixture(scope="module")
def ctrl_sound(world, model47):
    """`ctrl` with the landing's bound groups (xy, z: z gets one-sided parts), for certificate="sound": its
    anchors are the test's own landing states (so the radii are small and the QP runs), small gains; the
    landing's symmetry (output p = (x, y, z))."""
    starts = np.concatenate([_landing_states(seed) for seed in range(5)])
    return _controller(world, model47, starts, "position_xy", 1e-3, groups={"xy": [0, 1], "z": [2]})


def test_step_rows_is_step_quantities_on_the_rows(ctrl_sound, gated51, world):
    """Controller.step_rows: the rows of step_quantities' prediction, Q @ right and the same bound (its
    one-sided parts too), to rounding; None where it cannot serve (rows without the bound's components, a
    model without predict_rows_np)."""
    X = _landing_states(2)
    X[1, 2] = 0.02  # below the ground: outside the backup's region? either way both paths agree
    right = np.random.default_rng(4).normal(size=(3, 16, 5))
    P, S, e, info, finite = ctrl_sound.step_rows(X, POS, right)
    xs, Q, e0, info0 = ctrl_sound.step_quantities(X)
    np.testing.assert_allclose(P, xs[:, :, POS], rtol=0, atol=1e-12)
    np.testing.assert_allclose(S, np.matmul(Q[:, :, POS], right[:, None]), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(np.isinf(e), np.isinf(e0))
    np.testing.assert_allclose(e[np.isfinite(e)], e0[np.isfinite(e0)], rtol=0, atol=1e-12)
    assert set(info["parts"]) == set(info0["parts"]) == {"xy", "z", "z_below", "z_above"}
    for g in info0["parts"]:
        a, b = info["parts"][g], info0["parts"][g]
        np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
        np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(info["in_region"], info0["in_region"])
    assert finite.all() == (np.isfinite(xs).all() and np.isfinite(Q).all())
    assert ctrl_sound.step_rows(X, [0, 1], right[:, :, :2]) is None  # z missing from the rows
    system, backup = world
    plain = Controller(system, backup, gated51.model, ctrl_sound.bound, TS, TS_INNER)
    assert plain.step_rows(X, POS, right) is None  # no predict_rows_np
    unbound = Controller(system, backup, gated51, None, TS, TS_INNER)
    assert unbound.step_rows(X, POS, right) is None  # no bound
    with pytest.raises(ValueError, match=r"bound.groups.z: \[3\]"):
        ErrorBound(ctrl_sound.bound.components, ctrl_sound.bound.symmetry, ctrl_sound.bound.anchors,
                   ctrl_sound.bound.rel_future, ctrl_sound.bound.gains, ctrl_sound.bound.jump, False,
                   backup.certified_region, groups={"z": [3]})


class _FullPrediction:
    """The same predictor without `rows`: the filter then takes the full xs and Q."""

    def __init__(self, pred):
        self.pred, self.K, self.Ts = pred, pred.K, pred.Ts

    def __call__(self, X):
        return self.pred(X)


def _landing_states(seed):
    """Three quadrotors near each other and the pad, moving and turned."""
    rng = np.random.default_rng(seed)
    X = hover_starts(Quadrotor(), [[0.0, 0.0, 0.35], [0.22, 0.05, 0.55], [-0.1, 0.25, 0.9]])
    X[:, 3:5] = rng.uniform(-0.05, 0.05, (3, 2))
    X[:, 5] = rng.uniform(-0.6, 0.6, 3)
    X[:, 6:9] = rng.uniform(-0.3, 0.3, (3, 3))
    X[:, 12:16] += rng.uniform(-15, 15, (3, 4))
    return X


OPTIONS = [
    dict(),
    dict(torque_weight=10.0, pair_alpha=2.0, ground_alpha=150.0),
    dict(drop_redundant=False, drift="flow"),
    dict(ground=None, drift="shift", torque_weight=10.0),
    dict(drift="none", certificate="none"),
    dict(certificate="sound"),
    dict(certificate="sound", torque_weight=10.0, pair_alpha=2.0, ground_alpha=150.0),
]


def _option_id(o: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in o.items()) or "default"


@pytest.mark.parametrize("opts", OPTIONS, ids=_option_id)
def test_filter_on_the_position_rows_is_the_filter_on_the_full_prediction(world, ctrl, ctrl_sound, opts):
    """LandingCBFFilter on KoopmanPredictor.rows == on the full prediction: inputs (1e-10 V), fallbacks and
    their reasons, QP sizes and active rows, robust barriers, the rows kept in _G, last_prediction."""
    system, backup = world
    opts = dict(opts)
    cert = opts.pop("certificate", "statistical")
    kw = dict(ground_alpha=2.0, ground={"z0": 0.04, "curvature": 5.0})
    kw.update(opts)
    pred = KoopmanPredictor(ctrl_sound if cert == "sound" else ctrl, cert)
    fast = LandingCBFFilter(pred, system, backup, 3, **kw)
    slow = LandingCBFFilter(_FullPrediction(pred), system, backup, 3, **kw)
    solved = 0
    for seed, active in enumerate([None] * 3 + [[True, False, True], [False, True, False]]):
        X = _landing_states(seed)
        U0 = np.full((3, 4), 5.0) + np.random.default_rng(seed).uniform(-3, 3, (3, 4))
        active = None if active is None else np.array(active)
        (Uf, inf_f), (Us, inf_s) = fast(X, U0, active), slow(X, U0, active)
        np.testing.assert_allclose(Uf, Us, rtol=0, atol=1e-10)
        for a, b in zip(inf_f, inf_s, strict=True):
            for key in ("fallback", "reason", "status", "n_active"):
                assert getattr(a, key) == getattr(b, key)
            assert a.extra.keys() == b.extra.keys() and a.extra.get("qp_rows") == b.extra.get("qp_rows")
            for key in ("min_robust_ground", "min_robust_pair"):
                if key in a.extra:
                    assert a.extra[key] == pytest.approx(b.extra[key], abs=1e-12)
            np.testing.assert_allclose(a.bound_K, b.bound_K, rtol=1e-12, atol=1e-13)  # sound: rounding
            solved += not a.fallback and a.status != "inactive"
        np.testing.assert_allclose(fast._G, slow._G, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast._b, slow._b, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(fast.last_prediction, slow.last_prediction, rtol=0, atol=1e-12)
    assert solved >= 4  # the QP path is exercised, not only fallbacks


def test_filter_falls_back_on_a_non_finite_prediction_in_both_paths(world, gated51):
    """A state on the dictionary's pole: the agent falls back (prediction not certified), its neighbours
    with it, with the same reasons on the fast and the full path."""
    system, backup = world
    c = Controller(system, backup, gated51, None, TS, TS_INNER, margin=_margin())
    X = _landing_states(0)
    X[1, 2] = 0.025
    U0 = np.full((3, 4), 6.0)
    pred = KoopmanPredictor(c, "statistical")
    with np.errstate(divide="ignore"):  # the pole itself
        outs = [LandingCBFFilter(p, system, backup, 3, ground={"z0": 0.04, "curvature": 5.0})(X, U0)
                for p in (pred, _FullPrediction(pred))]
    (Uf, inf_f), (Us, inf_s) = outs
    np.testing.assert_array_equal(Uf, Us)
    assert [i.reason for i in inf_f] == [i.reason for i in inf_s]
    assert "prediction or error radius not certified" in inf_f[1].reason
    assert "neighbour 1" in inf_f[0].reason and "neighbour 1" in inf_f[2].reason


def test_batched_rows_are_the_per_agent_rows(world, ctrl):
    """_rows (every agent, ground and pairs at once, k innermost) == ground_rows and pair_rows per agent,
    normalised, with the same box-redundant rows and certificate minima (ground_value, pair_value)."""
    system, backup = world
    f = LandingCBFFilter(KoopmanPredictor(ctrl), system, backup, 3, ground_alpha=3.0, pair_alpha=2.0,
                         ground={"z0": 0.04, "curvature": 5.0}, drift="flow")
    X = _landing_states(5)
    U_b = backup.pi_np(X)
    P, Bm, D, radii, ok = f._predict(X, U_b)
    rows = f._rows(P, Bm, D, radii, ok, U_b)
    Pt, Bt, Dt = np.swapaxes(P, -1, -2), np.moveaxis(Bm, -1, 1), np.swapaxes(D, -1, -2)  # (N, K+1, ...)
    buf = f.buffer * np.arange(K + 1) / K

    def inflate(r, margin):
        out = r + margin
        out[:, 0] = 0.0
        return out

    gm, pm = f.ground_margin, f.pair_margin
    zb, rxy = inflate(radii["z_below"], gm + buf), inflate(radii["xy"], gm + buf)
    ga, gb, _ = f.ground_rows(Pt, zb, rxy, Bt, U_b, Dt)
    gh = f.ground_value(Pt, inflate(radii["z_below"], gm), inflate(radii["xy"], gm))
    pr = {g: inflate(radii[g], pm + buf) for g in RADII}
    rho0 = f.ball_radii({g: inflate(radii[g], pm) for g in RADII})
    for i in range(3):
        others = [j for j in range(3) if j != i]
        pa, pb, _ = f.pair_rows(Pt, pr, Bt, U_b, i, others, Dt)
        A = np.concatenate([ga[i], pa.reshape(-1, 4)])
        b = np.concatenate([gb[i], pb.reshape(-1)])
        need = ~box_redundant(A, b, f._u_min, f._u_max)
        normalise_rows(A, b, f.row_floor)
        np.testing.assert_allclose(rows["a_n"][i], A, rtol=0, atol=1e-13)
        np.testing.assert_allclose(rows["b_n"][i], b, rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(rows["need"][i], need)
        assert rows["min_ground"][i] == pytest.approx(gh[i].min(), abs=1e-14)
        assert rows["min_pair"][i] == pytest.approx(f.pair_value(Pt, rho0, i, others).min(), abs=1e-14)
    assert 0 < rows["need"].sum() < rows["need"].size  # some rows dropped, some kept
