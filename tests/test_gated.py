"""`GatedDictionary` (kcbf/dictionaries/gated.py) and its fit `fit_gated` (kcbf/koopman/edmd.py): the analytic
Jacobian against torch autograd, the smoothstep partition of unity (closed form, exact 0 / 1 outside the
blends, derivative by central differences), the exact state selector, the block-diagonal fit against per-band
`fit_edmd` and the gated prediction against the blend of two plain models (closed form, sensitivities
included), the config path (`pipeline.fit_model` with conf/dictionary/quadrotor47_gated.yaml), the sup and
Lipschitz bounds against sampled states, the checkpoint round trip, and the argument checks. Quadrotor-like
states (47-function base, W_i = Omega_i^2 ~ 2.5e5), float64, explicit tolerances."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _helpers import quad_starts

from kcbf.dictionaries import GatedDictionary, quadrotor_dictionary
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.edmd import fit_gated

EDGE, WIDTH = 0.5, 0.05
Z_PROBE = (0.3, 0.47, 0.5, 0.53, 1.0)  # below, inside the blend (both sides and its centre), above
BANDS = [(None, None), (0.5, None)]  # as conf/dictionary/quadrotor47_gated.yaml


@pytest.fixture(scope="module")
def gated():
    return GatedDictionary(quadrotor_dictionary(47), 2, [EDGE], WIDTH)


def _states(rng, B, z=(0.1, 1.5)):
    """Quadrotor-like states: small angles and rates, rotor speeds 497 +- 20 rad/s."""
    return quad_starts(rng, B, z, psi=None, tilt=0.2)


def _close(a, b, tol, scale):
    """|a - b| <= tol * scale elementwise (scale broadcast: a row's or a matrix's magnitude)."""
    err = np.abs(np.asarray(a) - np.asarray(b))
    scale = np.broadcast_to(scale, err.shape)
    bad = err > tol * scale
    assert not bad.any(), f"{bad.sum()} off: worst {err[bad].max():.3g} at scale {scale[bad].max():.3g}"


def _autograd_jacobian(f, x: torch.Tensor) -> np.ndarray:
    """Reverse-mode autograd Jacobian (B, D, n) of a batch map (rows independent: one backward pass per output
    of the batch sum; torch.func.jacrev gives the same but costs ~1.5 s of first-call set-up)."""
    xr = x.detach().clone().requires_grad_(True)
    y = f(xr).sum(0)
    rows = [torch.autograd.grad(y[i], xr, retain_graph=True)[0] for i in range(y.numel())]
    return torch.stack(rows, 1).numpy()


def _probe_states(seed=0, per_z=3):
    x = _states(np.random.default_rng(seed), per_z * len(Z_PROBE))
    x[:, 2] = np.repeat(Z_PROBE, per_z)
    return x


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return 3 * t**2 - 2 * t**3


@pytest.fixture(scope="module")
def pairs():
    """Synthetic snapshot pairs: a fixed random near-identity linear map plus noise; z over [0.1, 1.5]."""
    rng = np.random.default_rng(11)
    X = _states(rng, 1500)
    M = 0.01 * rng.normal(size=(16, 16))
    Xp = X + (X - X.mean(0)) @ M.T + 1e-3 * rng.normal(size=X.shape)
    return X, Xp


@pytest.fixture(scope="module")
def fitted_A(gated, pairs):
    """The gated fit of the config's bands on the synthetic pairs (ridge 1e-6)."""
    return torch.from_numpy(fit_gated(gated, *pairs, BANDS, ridge=1e-6))


# ------------------------------------------------------------------------------------------- features
def test_features_are_the_weighted_base_blocks(gated):
    """psi = [w_1 phi; w_2 phi] with the closed-form smoothstep weights; torch and numpy paths agree."""
    x = _probe_states()
    base = quadrotor_dictionary(47)
    with torch.no_grad():
        psi = gated(torch.from_numpy(x)).numpy()
        phi = base(torch.from_numpy(x)).numpy()
    s = _smoothstep((x[:, 2] - EDGE) / (2 * WIDTH) + 0.5)
    assert gated.D == 2 * base.D == 94 and gated.P == 2
    np.testing.assert_allclose(psi[:, gated.block(0)], (1 - s)[:, None] * phi, rtol=1e-14, atol=0)
    np.testing.assert_allclose(psi[:, gated.block(1)], s[:, None] * phi, rtol=1e-14, atol=0)
    z_np = gated.forward_np(x)
    _close(z_np, psi, 1e-12, np.abs(psi).max(1, keepdims=True))


def test_jacobian_matches_autograd_inside_and_outside_the_blend(gated):
    """dpsi/dx (numpy product rule plus the blend term in column z) == torch autograd of forward, per row
    relative to the row's magnitude (rows of W_i reach 2.5e5 per rad/s)."""
    x = torch.from_numpy(_probe_states(seed=1))
    J = gated.jacobian(x).numpy()
    Ja = _autograd_jacobian(gated, x)
    assert J.shape == Ja.shape == (x.shape[0], 94, 16)
    _close(J, Ja, 1e-10, np.abs(Ja).max(axis=2, keepdims=True))
    # the blend term is really there: inside the blend the z column differs from w dphi/dz by phi dw/dz
    inside = np.abs(x[:, 2].numpy() - EDGE) < WIDTH
    base_J = quadrotor_dictionary(47).jacobian(x).numpy()
    w, _ = gated.weights_np(x.numpy())
    blend = J[:, gated.block(1), 2] - w[:, 1, None] * base_J[:, :, 2]
    assert np.abs(blend[inside]).max() > 1e5 and np.abs(blend[~inside]).max() == 0.0


def test_jacobian_matches_central_differences(gated):
    """An independent check of the z column (the blend): central differences of forward_np, h = 1e-6."""
    x = _probe_states(seed=2, per_z=1)
    J = gated.features_and_jacobian_np(x)[1]
    h = 1e-6
    xp, xm = x.copy(), x.copy()
    xp[:, 2] += h
    xm[:, 2] -= h
    fd = (gated.forward_np(xp) - gated.forward_np(xm)) / (2 * h)
    scale = np.abs(J[:, :, 2]).max(axis=1, keepdims=True)
    np.testing.assert_allclose(fd, J[:, :, 2], rtol=0, atol=1e-6 * scale.max())


# ------------------------------------------------------------------------------------------- weights
@pytest.mark.parametrize("edges,width", [([0.5], 0.05), ([0.3, 0.8], 0.05), ([0.5, 0.55], 0.05)],
                         ids=["two_blocks", "three_blocks", "overlapping_blends"])
def test_weights_are_a_smooth_partition_of_unity(edges, width):
    """w >= 0, sum w = 1, w exactly 0 / 1 outside every edge -+ width, dw/dz by central differences (also at
    the ends of the blends, where the smoothstep is C^1), sup |dw| <= 3 / (4 width); torch == numpy."""
    g = GatedDictionary(quadrotor_dictionary(47), 2, edges, width)
    z = np.concatenate([np.linspace(0.0, 1.2, 1201), np.array(edges) - width, np.array(edges) + width,
                        np.array(edges)])
    x = np.zeros((z.size, 16))
    x[:, 2] = z
    w, dw = g.weights_np(x)
    assert w.shape == dw.shape == (z.size, len(edges) + 1)
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=0, atol=2e-16)
    np.testing.assert_allclose(dw.sum(1), 0.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(g.weights(torch.from_numpy(x)).numpy(), w)
    # closed form: s_p = S((z - e_p) / (2 width) + 1/2)
    s = _smoothstep((z[:, None] - np.asarray(edges)[None]) / (2 * width) + 0.5)
    S = np.concatenate([np.ones((z.size, 1)), s, np.zeros((z.size, 1))], 1)
    np.testing.assert_allclose(w, S[:, :-1] - S[:, 1:], rtol=0, atol=1e-15)
    # outside all blends: exactly one block, weight exactly 1
    far = np.all(np.abs(z[:, None] - np.asarray(edges)[None]) >= width, axis=1)
    assert far.sum() > 500
    assert set(np.unique(w[far])) == {0.0, 1.0} and (dw[far] == 0.0).all()
    # ordered bands: below the first edge block 0, above the last the last block
    assert (w[z <= edges[0] - width, 0] == 1.0).all() and (w[z >= edges[-1] + width, -1] == 1.0).all()
    h = 1e-7
    xp, xm = x.copy(), x.copy()
    xp[:, 2] += h
    xm[:, 2] -= h
    fd = (g.weights_np(xp)[0] - g.weights_np(xm)[0]) / (2 * h)
    # central differences are O(h^2) inside a blend, O(h |S''|) at its ends (S'' jumps by 6 / (2 width)^2)
    np.testing.assert_allclose(dw, fd, rtol=0, atol=h * 6 / (2 * width) ** 2 + 1e-7)
    assert np.abs(dw).max() <= 3 / (4 * width) * (1 + 1e-12)
    assert np.abs(dw).max() >= 0.99 * 3 / (4 * width)  # reached at the centre of a blend


def test_weights_at_the_edge_are_one_half(gated):
    """At z = edge: w = (1/2, 1/2) exactly and dw/dz = -+ 3 / (4 width), the steepest point of the blend."""
    x = np.zeros((1, 16))
    x[0, 2] = EDGE
    w, dw = gated.weights_np(x)
    np.testing.assert_array_equal(w, [[0.5, 0.5]])
    np.testing.assert_allclose(dw, [[-3 / (4 * WIDTH), 3 / (4 * WIDTH)]], rtol=1e-15)


# ------------------------------------------------------------------------------------------- selector
def test_selector_recovers_the_state(gated):
    """C_x psi(x) = sum_p w_p x = x: exactly outside the blend, to rounding (1e-15 relative) inside it."""
    C = gated.selector()
    assert C.shape == (16, 94) and C.dtype == torch.float64
    C_phi = quadrotor_dictionary(47).selector().numpy()
    np.testing.assert_array_equal(C.numpy(), np.concatenate([C_phi, C_phi], 1))
    x = _probe_states(seed=3, per_z=4)
    with torch.no_grad():
        back = (gated(torch.from_numpy(x)) @ C.T).numpy()
    outside = np.abs(x[:, 2] - EDGE) >= WIDTH
    np.testing.assert_array_equal(back[outside], x[outside])
    np.testing.assert_allclose(back, x, rtol=1e-15, atol=0)
    with pytest.raises(NotImplementedError, match="selector"):
        _ = gated.state_index


# ------------------------------------------------------------------------------------------- fit
@pytest.mark.parametrize("bands,kw", [
    (BANDS, {"ridge": 0.0, "increment": True, "fix_constant": True}),
    ([(None, 0.6), (0.4, 1.2)], {"ridge": 1e-4, "increment": False, "fix_constant": False}),
    (BANDS, {"ridge": 1e-6, "increment": False, "fix_constant": True}),
], ids=["config_bands", "bounded_bands_plain_ridge", "plain_fixed_constant"])
def test_fit_gated_is_blockdiag_of_per_band_edmd(gated, pairs, bands, kw):
    """Each diagonal block == fit_edmd of the base features on the pairs whose start z lies in the band
    (inclusive), with the same ridge / increment / fixed constant row; off-diagonal blocks exactly 0."""
    X, Xp = pairs
    A = fit_gated(gated, X, Xp, bands, **kw)
    assert A.shape == (94, 94)
    base = gated.base
    for p, (lo, hi) in enumerate(bands):
        m = np.ones(len(X), dtype=bool)
        if lo is not None:
            m &= X[:, 2] >= lo
        if hi is not None:
            m &= X[:, 2] <= hi
        assert 200 < m.sum() < len(X) or (lo is None and hi is None)
        with torch.no_grad():
            Z, Zp = base(torch.from_numpy(X[m])).numpy(), base(torch.from_numpy(Xp[m])).numpy()
        fixed = {0: np.eye(47)[0]} if kw["fix_constant"] else None
        ref = fit_edmd(Z, Zp, ridge=kw["ridge"], increment=kw["increment"], fixed_rows=fixed)
        np.testing.assert_array_equal(A[gated.block(p), gated.block(p)], ref)
        if kw["fix_constant"]:
            np.testing.assert_array_equal(A[gated.block(p), gated.block(p)][0], np.eye(47)[0])
        else:  # least squares alone does not give the exact constant row
            assert not np.array_equal(A[gated.block(p), gated.block(p)][0], np.eye(47)[0])
        for q in range(gated.P):
            if q != p:
                assert not A[gated.block(p), gated.block(q)].any()
    # the two bands really give different models (the second block is not a copy of the first)
    assert np.abs(A[gated.block(0), gated.block(0)] - A[gated.block(1), gated.block(1)]).max() > 1e-6


def test_gated_model_predicts_the_blend_of_the_band_models(gated, fitted_A):
    """x_hat_k = w_1 P_1,k + w_2 P_2,k (two plain KoopmanModels of the blocks) and
    Q_k = w_1 Q_1,k + w_2 Q_2,k + (dw_1 P_1,k + dw_2 P_2,k) e_z^T; torch and numpy paths agree."""
    A = fitted_A
    K = 8
    model = KoopmanModel(gated, A, K)
    m1 = KoopmanModel(gated.base, A[gated.block(0), gated.block(0)], K)
    m2 = KoopmanModel(gated.base, A[gated.block(1), gated.block(1)], K)
    x = _probe_states(seed=4, per_z=4)
    xs, Q = model.predict_np(x)
    (p1, q1), (p2, q2) = m1.predict_np(x), m2.predict_np(x)
    w, dw = gated.weights_np(x)
    ref = w[:, 0, None, None] * p1 + w[:, 1, None, None] * p2
    ref_Q = w[:, 0, None, None, None] * q1 + w[:, 1, None, None, None] * q2
    ref_Q[..., 2] += dw[:, 0, None, None] * p1 + dw[:, 1, None, None] * p2
    _close(xs, ref, 1e-10, np.abs(ref).max(-1, keepdims=True))
    _close(Q, ref_Q, 1e-9, np.abs(ref_Q).max((-2, -1), keepdims=True))
    # the blocks differ where it matters: the blend is not trivially one of them
    assert np.abs(p1 - p2)[..., 2].max() > 1e-4
    # one block only outside the blend
    low, high = x[:, 2] <= EDGE - WIDTH, x[:, 2] >= EDGE + WIDTH
    np.testing.assert_allclose(xs[low], p1[low], rtol=1e-12, atol=1e-12 * np.abs(p1).max())
    np.testing.assert_allclose(xs[high], p2[high], rtol=1e-12, atol=1e-12 * np.abs(p2).max())
    xt, Qt = model.predict(torch.from_numpy(x))
    _close(xt.numpy(), xs, 1e-10, np.abs(xs).max(-1, keepdims=True))
    _close(Qt.numpy(), Q, 1e-9, np.abs(Q).max((-2, -1), keepdims=True))


def test_pipeline_fits_the_configured_bands(pairs, fitted_A):
    """`pipeline.fit_model` with dictionary=quadrotor47_gated builds fit_gated(..., fit_bands, edmd.*)."""
    import copy

    from omegaconf import OmegaConf

    from kcbf import pipeline
    from kcbf.config import load_config
    from kcbf.data.dataset import TrajectoryDataset
    from kcbf.systems.quadrotor import Quadrotor

    X, Xp = pairs
    # two-sample trajectories: data.pairs() gives back exactly (X, Xp)
    data = TrajectoryDataset(np.stack([X, Xp], 1), np.full(len(X), 2), 0.01)
    ov = ["progress=false", "logger=none", "experiment=quadrotor_landing", "dictionary=quadrotor47_gated",
          "horizon=4", "edmd.max_spectral_radius=null",
          "edmd.max_scaled_norm=null"]  # the synthetic pairs are ill-conditioned; this checks the wiring only
    cfg = load_config(ov)
    model = pipeline.fit_model(cfg, Quadrotor(), data)
    d = model.dictionary
    assert isinstance(d, GatedDictionary) and (d.coord, d.edges, d.width, d.P) == (2, [0.5], 0.05, 2)
    # fitted_A is fit_gated(gated, X, Xp, BANDS, ridge=1e-6) with the defaults increment, fix_constant
    assert (cfg.edmd.ridge, cfg.edmd.increment, cfg.edmd.fix_constant) == (1e-6, True, True)
    np.testing.assert_array_equal(model.A.numpy(), fitted_A.numpy())
    assert model.K == 4 and model.info["blocks"] == 2
    for key, value, match in (("dictionary.fit_bands", None, r"dictionary\.fit_bands: needs one"),
                              ("dictionary.fit_bands", [[None, None]], "need 2 bands"),
                              ("edmd.spectral_cap", 0.99, "spectral_cap is not supported"),
                              # the default conditioning check: ridge up to 1 leaves ||S^-1 A S|| ~ 123 here
                              ("edmd.max_scaled_norm", 100.0, r"edmd\.max_scaled_norm: the fitted A")):
        bad = copy.deepcopy(cfg)
        OmegaConf.update(bad, key, value)
        with pytest.raises(ValueError, match=match):
            pipeline.fit_model(bad, Quadrotor(), data)


# ------------------------------------------------------------------------------------------- bounds
BOX_LO = np.array([-1, -1, 0.2, -0.3, -0.3, -0.6, -1, -1, -1, -0.5, -0.5, -0.5, 470, 470, 470, 470.0])
BOX_HI = np.array([1, 1, 1.5, 0.3, 0.3, 0.6, 1, 1, 1, 0.5, 0.5, 0.5, 530, 530, 530, 530.0])


def _box(seed, n):
    x = BOX_LO + (BOX_HI - BOX_LO) * np.random.default_rng(seed).random((n, 16))
    x[: n // 2, 2] = np.random.default_rng(seed + 1).uniform(EDGE - WIDTH, EDGE + WIDTH, n // 2)  # the blend
    return x


def test_feature_sup_bounds_the_base_features():
    """|phi_i(x)| <= feature_sup_i on the box (sampled, corners included); exact where the sup is a closed
    form (1, the state, W_i = Omega_i^2, b3z W_i = c_theta c_phi W_i with 0 in the angle boxes); inf at a
    pole."""
    d = quadrotor_dictionary(47)
    sup = d.feature_sup(BOX_LO, BOX_HI)
    assert sup.shape == (47,) and np.isfinite(sup).all()
    corners = np.where(np.random.default_rng(5).random((64, 16)) < 0.5, BOX_LO, BOX_HI)
    x = np.concatenate([_box(5, 4000), corners])
    phi = d.forward_np(x)
    assert (np.abs(phi) <= sup * (1 + 1e-12)).all()
    assert sup[0] == 1.0
    np.testing.assert_array_equal(sup[1:17], np.maximum(np.abs(BOX_LO), np.abs(BOX_HI)))
    np.testing.assert_allclose(sup[35:39], 530.0**2, rtol=1e-15)
    np.testing.assert_allclose(sup[[25, 28, 31, 34]], 530.0**2, rtol=1e-15)  # b3z W_i
    # the sampled maximum comes close to it for every feature (the bound is not vacuous)
    assert (np.abs(phi).max(0) >= 0.5 * sup).all()
    hi = BOX_HI.copy()
    hi[4] = 2.0  # theta reaches pi / 2: tan, sec unbounded
    assert np.isinf(d.feature_sup(BOX_LO, hi)).any()


def test_lipschitz_bound_dominates_the_sampled_jacobian(gated):
    """lipschitz_bound >= max ||dpsi/dx||_2 over sampled states (half of them in the blend), and >= the
    difference quotients of random nearby pairs; inf when the base has no feature_sup or the box a pole."""
    x = _box(6, 600)
    J = gated.features_and_jacobian_np(x)[1]
    emp = np.linalg.norm(J, ord=2, axis=(1, 2)).max()
    L = gated.lipschitz_bound(BOX_LO, BOX_HI)
    assert math.isfinite(L) and L >= emp
    assert L <= 20 * emp  # and of the right order (the blend term phi dw/dz dominates)
    rng = np.random.default_rng(7)
    y = np.clip(x + 1e-3 * rng.normal(size=x.shape) * (BOX_HI - BOX_LO), BOX_LO, BOX_HI)
    dpsi = np.linalg.norm(gated.forward_np(y) - gated.forward_np(x), axis=1)
    assert (dpsi <= L * np.linalg.norm(y - x, axis=1)).all()
    # the blocks alone: the bound is the base's plus the blend's term
    Lb = gated.base.lipschitz_bound(BOX_LO, BOX_HI)
    sup = np.linalg.norm(gated.base.feature_sup(BOX_LO, BOX_HI))
    assert L == pytest.approx(Lb + sup * math.sqrt(2) * 3 / (4 * WIDTH), rel=1e-12)
    hi = BOX_HI.copy()
    hi[3] = 2.0
    assert gated.lipschitz_bound(BOX_LO, hi) == math.inf
    # theta reaches its pole with omega_3 pinned at 0: feature_sup of omega_3 t_theta ... is 0 * inf = NaN;
    # the bound must still be inf (regression: it was NaN)
    lo, hi = BOX_LO.copy(), BOX_HI.copy()
    hi[4] = 2.0
    lo[11] = hi[11] = 0.0
    sup = gated.base.feature_sup(lo, hi)
    assert not np.isnan(sup).any() and np.isinf(sup).any()  # 0 * inf is reported as no bound (inf)
    assert gated.lipschitz_bound(lo, hi) == math.inf
    from kcbf.dictionaries import monomial_dictionary

    mono = GatedDictionary(monomial_dictionary(16, 1), 2, [0.5], 0.05)
    assert mono.lipschitz_bound(BOX_LO, BOX_HI) == math.inf


# ------------------------------------------------------------------------------------------- checkpoint
def test_checkpoint_round_trip_reproduces_the_gated_predictions(gated, fitted_A, tmp_path):
    """Controller(save) -> load_controller: the gated dictionary (spec: base, coord, edges, width) and A come
    back; predict_np and predict are bit-identical."""
    from kcbf.backup import HoverPD
    from kcbf.backup.base import rollout
    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.export import Controller, load_controller
    from kcbf.systems.quadrotor import Quadrotor

    K = 3
    model = KoopmanModel(gated, fitted_A, K)
    world = Quadrotor()
    pol = HoverPD(world)
    x0 = _probe_states(seed=8, per_z=2)
    with torch.no_grad():
        win = rollout(world, pol, torch.from_numpy(x0), 1e-3, 0.01, K + 1).numpy()
    sym = world.symmetry("translation_xy")
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win),
                       torch.ones(K + 1, len(sym.distance_coords), dtype=torch.float64),
                       torch.zeros(K + 1, dtype=torch.float64), False, pol.certified_region)
    ctrl = Controller(world, pol, model, bound, Ts=0.01, ts=1e-3)
    ctrl2 = load_controller(ctrl.save(tmp_path / "gated.pt"), system="quadrotor")
    d2 = ctrl2.model.dictionary
    assert isinstance(d2, GatedDictionary) and d2.spec() == gated.spec()
    assert d2.spec()["base"]["class"] == "kcbf.dictionaries.quadrotor.QuadrotorDictionary"
    assert d2.spec()["base"]["spec"]["type"] == "quadrotor" and d2.base.variant == 47
    np.testing.assert_array_equal(ctrl2.model.A.numpy(), model.A.numpy())
    x = _probe_states(seed=9, per_z=3)
    (xs, Q), (xs2, Q2) = model.predict_np(x), ctrl2.model.predict_np(x)
    np.testing.assert_array_equal(xs2, xs)
    np.testing.assert_array_equal(Q2, Q)
    (xt, Qt), (xt0, Qt0) = ctrl2.predict(torch.from_numpy(x)), ctrl.predict(torch.from_numpy(x))
    np.testing.assert_array_equal(xt.numpy(), xt0.numpy())  # the public API, whichever path it takes
    np.testing.assert_array_equal(Qt.numpy(), Qt0.numpy())
    (xt, Qt), (xt0, Qt0) = ctrl2.model.predict(torch.from_numpy(x)), model.predict(torch.from_numpy(x))
    np.testing.assert_array_equal(xt.numpy(), xt0.numpy())  # and the torch path
    np.testing.assert_array_equal(Qt.numpy(), Qt0.numpy())


# ------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kw,match", [
    ({"edges": [0.5, 0.5]}, "edges"),
    ({"edges": [0.8, 0.4]}, "edges"),
    ({"edges": []}, "edges"),
    ({"edges": [float("nan")]}, "edges"),
    ({"width": 0.0}, "width"),
    ({"width": -0.1}, "width"),
    ({"width": float("inf")}, "width"),
    ({"width": "0.05"}, "width"),
    ({"coord": 16}, "coord"),
    ({"coord": -1}, "coord"),
    ({"coord": 2.0}, "coord"),
    ({"coord": True}, "coord"),
])
def test_bad_gated_arguments_name_the_key(kw, match):
    """Edges not finite and strictly increasing, width not a positive finite number, coord not an int state
    index: ValueError naming dictionary.<key>."""
    args = {"coord": 2, "edges": [0.5], "width": 0.05, **kw}
    with pytest.raises(ValueError, match=rf"dictionary\.{match}"):
        GatedDictionary(quadrotor_dictionary(47), **args)


def test_bad_gated_configs_and_bands(gated, pairs):
    """The gated factory: a missing / learned / nested base, an unknown key, fit_bands kept for the fit;
    fit_gated: band count, a band with fewer than 2 D_phi samples (named with its bounds)."""
    from _helpers import F, lift

    from kcbf.systems.quadrotor import Quadrotor

    q = Quadrotor()
    node = {"_target_": F + "gated", "coord": 2, "edges": [0.5], "width": 0.05, "fit_bands": BANDS}
    with pytest.raises(ValueError, match="base"):
        lift(q, node)
    for bad in ({"_target_": F + "neural"}, {"_target_": F + "gated"}):
        with pytest.raises(ValueError, match="closed-form"):
            lift(q, {**node, "base": bad})
    with pytest.raises(ValueError, match=r"dictionary\.colour: not an option"):
        lift(q, {**node, "base": {"_target_": F + "handcrafted"}, "colour": "red"})
    g = lift(q, {**node, "base": {"_target_": F + "handcrafted"}})
    assert g.spec() == gated.spec() and g.fit_bands == BANDS
    X, Xp = pairs
    with pytest.raises(ValueError, match="need 2 bands"):
        fit_gated(gated, X, Xp, [(None, None)])
    with pytest.raises(ValueError, match="need 2 bands"):
        fit_gated(gated, X, Xp, BANDS + [(1.0, None)])
    n_top = int((X[:, 2] >= 1.49).sum())
    assert n_top < 94
    with pytest.raises(ValueError, match=rf"fit_bands\[0\] = \[1.49, None\]: only {n_top} samples"):
        fit_gated(gated, X, Xp, [(1.49, None), (None, None)])
