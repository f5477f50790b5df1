"""EDMD (eq. 13a) and the Koopman model's prediction and sensitivity (eq. 11)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.io
import torch

from kcbf.backup import BrakeAndTurn
from kcbf.backup.base import rollout
from kcbf.data import collect_backup_data, load_mat_trajectories
from kcbf.dictionaries import dubins_dictionary, monomial_dictionary
from kcbf.koopman import KoopmanModel, fit_edmd, lifted_residuals
from kcbf.systems import DubinsCar

F64 = torch.float64
K = 16
RIDGE = 1e-9
E0 = np.eye(21)[0]  # the constant feature's row of A stays e_0


def _fit(dictionary, X: np.ndarray, Xp: np.ndarray, ridge: float = RIDGE,
         increment: bool = True) -> np.ndarray:
    return fit_edmd(dictionary.forward_np(X), dictionary.forward_np(Xp), ridge=ridge, increment=increment,
                    fixed_rows={0: np.eye(dictionary.D)[0]})


@pytest.fixture(scope="module")
def authors(ref_dir):
    ds = load_mat_trajectories(ref_dir / "dubin_train_data.mat")
    raw = scipy.io.loadmat(ref_dir / "dubin_learned_koopman.mat")
    # (16, 4, 21): C K^k for k = 1..16
    CK = np.stack([np.asarray(c, dtype=np.float64) for c in raw["CK_pows"].ravel()])
    return ds, CK


@pytest.fixture(scope="module")
def ref_model(authors):
    ds, _ = authors
    d = dubins_dictionary()
    X, Xp = ds.pairs()
    return KoopmanModel(d, torch.from_numpy(_fit(d, X, Xp)), K)


@pytest.fixture(scope="module")
def broad_model():
    """Model on data that cover Omega (v0 in [0, v_max]); the authors' data all start at v = v_max, so their
    fit cannot know the sensitivity to v0."""
    car = DubinsCar()
    ds = collect_backup_data(car, BrakeAndTurn(car), [-1.6, -1, 0, 0], [1.6, 1, 0.15, 2 * math.pi], 400, 33,
                             Ts=0.1, ts=0.02, seed=0, progress=False)
    d = dubins_dictionary()
    X, Xp = ds.pairs()
    return KoopmanModel(d, torch.from_numpy(_fit(d, X, Xp)), K)


# ------------------------------------------------------------------------- (a) the authors' model
def test_edmd_reproduces_authors_predictions(authors, ref_model):
    ds, CK = authors
    assert CK.shape == (16, 4, 21)
    x0 = ds.x[:, 0]
    xs, _ = ref_model.predict_np(x0)
    theirs = np.einsum("knd,bd->bkn", CK, dubins_dictionary().forward_np(x0))  # (B, 16, 4), k = 1..16
    err = np.abs(xs[:, 1:16] - theirs[:, :15]).max()
    # measured 1.2e-6
    assert err < 1e-5, f"max deviation from the authors' C K^k phi(x0) over 15 steps: {err:.3e}"
    # both models reproduce the training trajectories themselves
    assert np.abs(xs[:, :16] - ds.x).max() < 2e-5  # measured 8.2e-6
    assert np.abs(theirs[:, :15] - ds.x[:, 1:]).max() < 2e-5  # measured 9.1e-6
    # the constant feature's row is kept exactly and C_x A^0 phi(x) = x
    np.testing.assert_array_equal(ref_model.A[0].numpy(), E0)
    np.testing.assert_array_equal(xs[:, 0], x0)


def test_lifted_residuals(authors, ref_model):
    ds, _ = authors
    d = ref_model.dictionary
    X, Xp = ds.pairs()
    Z, Zp = d.forward_np(X), d.forward_np(Xp)
    A = ref_model.A.numpy()
    r = lifted_residuals(A, Z, Zp)
    assert r.shape == (X.shape[0],)
    np.testing.assert_allclose(r, np.linalg.norm(Z @ A.T - Zp, axis=1), rtol=1e-12, atol=1e-15)
    assert r.max() < 0.05  # a lifted one-step residual, not the state residual (Prop. 2)
    # the least-squares optimum: perturbing A increases the data misfit
    rng = np.random.default_rng(0)
    P = rng.standard_normal(A.shape) * 1e-4
    P[0] = 0
    assert np.sum(lifted_residuals(A + P, Z, Zp) ** 2) > np.sum(r**2)


# ------------------------------------------------------------------------------ (b) linear system
@pytest.mark.parametrize("increment", [True, False])
def test_edmd_recovers_linear_system(increment):
    rng = np.random.default_rng(1)
    n = 3
    M = rng.standard_normal((n, n))
    M /= 1.2 * np.abs(np.linalg.eigvals(M)).max()
    x = rng.standard_normal((200, n))
    xp = x @ M.T
    d = monomial_dictionary(n, 1)  # [1, x]
    assert d.D == n + 1
    A = fit_edmd(d.forward_np(x), d.forward_np(xp), ridge=0.0, increment=increment)
    T = np.eye(n + 1)
    T[1:, 1:] = M
    np.testing.assert_allclose(A, T, rtol=0, atol=1e-10)


# ---------------------------------------------------------------- (c) increment vs plain, bad input
def test_increment_and_plain_agree_without_ridge(authors):
    rng = np.random.default_rng(2)
    # well conditioned: the matrices themselves agree
    Z = np.hstack([np.ones((300, 1)), rng.standard_normal((300, 5))])
    Zp = Z @ rng.standard_normal((6, 6)).T * 0.3 + 0.01 * rng.standard_normal((300, 6))
    fixed = {0: np.eye(6)[0]}
    A_inc = fit_edmd(Z, Zp, 0.0, True, fixed)
    A_plain = fit_edmd(Z, Zp, 0.0, False, fixed)
    np.testing.assert_allclose(A_inc, A_plain, rtol=0, atol=1e-12)
    # with ridge they differ (the ridge shrinks to I, resp. to 0)
    assert np.abs(fit_edmd(Z, Zp, 1.0, True, fixed) - fit_edmd(Z, Zp, 1.0, False, fixed)).max() > 1e-3
    # the authors' Dubins data (cond(Z) ~ 1e8): predictions agree
    ds, _ = authors
    d = dubins_dictionary()
    X, Xp = ds.pairs()
    m_inc = KoopmanModel(d, torch.from_numpy(_fit(d, X, Xp, 0.0, True)), K)
    m_plain = KoopmanModel(d, torch.from_numpy(_fit(d, X, Xp, 0.0, False)), K)
    np.testing.assert_allclose(m_inc.predict_np(X)[0], m_plain.predict_np(X)[0], rtol=0, atol=1e-9)


def test_fixed_rows_are_exact():
    rng = np.random.default_rng(3)
    Z = rng.standard_normal((50, 4))
    Zp = rng.standard_normal((50, 4))
    row = np.array([0.5, -1.0, 2.0, 0.25])
    A = fit_edmd(Z, Zp, 1e-3, True, {2: row})
    np.testing.assert_array_equal(A[2], row)


@pytest.mark.parametrize("ridge", [-1e-9, -1.0, float("nan"), float("inf")])
def test_bad_ridge_raises(ridge):
    Z = np.random.default_rng(4).standard_normal((20, 3))
    with pytest.raises(ValueError):
        fit_edmd(Z, Z, ridge=ridge)


@pytest.mark.parametrize("where", ["Z", "Zp"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_data_raise(where, bad):
    rng = np.random.default_rng(5)
    Z, Zp = rng.standard_normal((20, 3)), rng.standard_normal((20, 3))
    (Z if where == "Z" else Zp)[7, 1] = bad
    with pytest.raises(ValueError):
        fit_edmd(Z, Zp, ridge=1e-6)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        fit_edmd(np.zeros((10, 3)), np.zeros((10, 4)))
    with pytest.raises(ValueError):
        fit_edmd(np.zeros(10), np.zeros(10))


def test_model_rejects_bad_arguments():
    d = dubins_dictionary()
    with pytest.raises(ValueError):
        KoopmanModel(d, torch.eye(21, dtype=F64), 0)
    with pytest.raises(ValueError):
        KoopmanModel(d, torch.eye(20, dtype=F64), 4)


# ------------------------------------------------------------------------------- (d) sensitivity
def _states_away_from_stop(n: int, seed: int) -> torch.Tensor:
    """v in [0.03, 0.15] (the sampled flow is non-smooth at v = 0), away from the kinks of the stop rule
    (|v0| = (m + 1/2) a_max ts, where the number of braking steps changes)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.empty(4 * n, 4, dtype=F64)
    x[:, 0] = 3.2 * torch.rand(4 * n, generator=gen, dtype=F64) - 1.6
    x[:, 1] = 2.0 * torch.rand(4 * n, generator=gen, dtype=F64) - 1.0
    x[:, 2] = 0.03 + 0.12 * torch.rand(4 * n, generator=gen, dtype=F64)
    x[:, 3] = 2 * math.pi * torch.rand(4 * n, generator=gen, dtype=F64)
    dv = 0.1 * 0.02
    frac = torch.remainder(x[:, 2] / dv, 1.0)
    keep = (frac - 0.5).abs() * dv > 1e-5
    return x[keep][:n]


def _central_difference(fn, x: torch.Tensor, h: float) -> torch.Tensor:
    """fn: (B, n) -> (B, K+1, n); returns (B, K+1, n, n) d fn / d x."""
    cols = []
    for j in range(x.shape[1]):
        e = torch.zeros(x.shape[1], dtype=F64)
        e[j] = h
        cols.append((fn(x + e) - fn(x - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("which", ["ref_model", "broad_model"])
def test_Q_is_the_derivative_of_the_prediction(request, which):
    model = request.getfixturevalue(which)
    x = _states_away_from_stop(200, seed=6)
    xs, Q = model.predict(x)
    assert xs.shape == (200, K + 1, 4) and Q.shape == (200, K + 1, 4, 4)
    torch.testing.assert_close(Q[:, 0], torch.eye(4, dtype=F64).expand(200, 4, 4), rtol=0, atol=0)
    with torch.no_grad():
        fd = _central_difference(lambda y: model.predict(y, with_sensitivity=False)[0], x, 1e-6)
    err = (fd - Q).abs().max()
    assert err < 1e-6, f"Q vs central differences of x_hat: {err:.3e}"  # measured 2.6e-9


def test_Q_matches_true_flow_sensitivity(broad_model):
    """Position rows of Q_k (what a position barrier uses) vs central differences of the true sampled flow.

    Tolerances are the model's measured accuracy (max over 200 states and k = 0..16), with ~2-3x margin:
    d p_k / d(X, Y) 3.0e-6, d p_k / d theta0 5.5e-4 (|true| <= 0.088), d p_k / d v0 0.15 (|true| <= 1.46,
    median over states of the worst k 0.038): the stop distance v0^2 / (2 a_max) and the stop time are not
    polynomial in the features, so the v0-sensitivity is the least accurate."""
    car = DubinsCar()
    policy = BrakeAndTurn(car)
    x = _states_away_from_stop(200, seed=7)
    _, Q = broad_model.predict(x)
    with torch.no_grad():
        fd = _central_difference(lambda y: rollout(car, policy, y, 0.02, 0.1, K + 1), x, 1e-6)
    err = (fd - Q)[:, :, :2].abs()  # (B, K+1, 2 position rows, 4 columns)
    per_col = err.amax(dim=(0, 1, 2))
    print(f"\n|Q - dPhi/dx| position rows, max per column (X, Y, v, theta): {per_col.tolist()}")
    assert per_col[0] < 1e-5 and per_col[1] < 1e-5
    assert per_col[3] < 2e-3
    assert per_col[2] < 0.3
    assert float(err[..., 2].amax(dim=(1, 2)).median()) < 0.06
    # relative to the size of the true sensitivity, the theta-column is accurate to ~0.6 %
    true_theta = fd[:, 1:, :2, 3].abs().amax()
    assert per_col[3] / true_theta < 2e-2
    # sanity: the truth is not trivially small
    assert fd[:, :, :2, 2].abs().max() > 1.0


# ------------------------------------------------------------------------------- (e) numpy path
def test_predict_np_equals_predict(broad_model, ref_model):
    x = _states_away_from_stop(100, seed=8)
    x[:5, 2] = torch.tensor([0.0, -0.1, 0.15, 1e-3, -0.15], dtype=F64)
    for model in (ref_model, broad_model):
        xs, Q = model.predict(x)
        xs_np, Q_np = model.predict_np(x.numpy())
        np.testing.assert_allclose(xs_np, xs.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(Q_np, Q.numpy(), rtol=0, atol=1e-12)
        xs2, none = model.predict(x, with_sensitivity=False)
        assert none is None
        torch.testing.assert_close(xs2, xs, rtol=0, atol=0)


def test_model_powers_and_norms(broad_model):
    m = broad_model
    assert m.CA.shape == (K + 1, 4, 21)
    torch.testing.assert_close(m.CA[0], m.C, rtol=0, atol=0)
    torch.testing.assert_close(m.CA[5], m.C @ torch.linalg.matrix_power(m.A, 5), rtol=1e-12, atol=1e-12)
    norms = m.norms((0, 1))
    assert norms.shape == (K + 1,)
    torch.testing.assert_close(norms[0], torch.tensor(1.0, dtype=F64), rtol=0, atol=1e-15)
    # broad data make the fit marginally stable (a fixed point exists: rho = 1 for the constant)
    assert 1.0 - 1e-9 <= m.spectral_radius() < 1.01


# ---- conditioning (edmd.max_scaled_norm) -----------------------------------------------------------------
def _collinear(seed: int = 0, eps: float = 1e-9):
    """z = [1, x, x + eps noise] for a contracting 1-D map: the last two features are nearly collinear, so
    plain least squares puts huge opposite weights on them; features of very different units (x 1e3)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, 400)
    xp = 0.9 * x + 0.01 * rng.normal(size=x.size)

    def lift(v, noise):
        return np.stack([np.ones_like(v), 1e3 * v, v + eps * noise], axis=1)

    return lift(x, rng.normal(size=x.size)), lift(xp, rng.normal(size=x.size))


def test_scaled_norm_is_unit_free_and_matches_a_direct_computation():
    from kcbf.pipeline.fit import scaled_norm

    rng = np.random.default_rng(1)
    Z = rng.normal(size=(50, 3)) * np.array([1.0, 1e3, 1e-3])
    A = rng.normal(size=(3, 3))
    S = np.diag(np.sqrt((Z**2).mean(0)))
    direct = np.linalg.norm(np.linalg.inv(S) @ A @ S, 2)
    assert scaled_norm(A, Z) == pytest.approx(direct, rel=1e-12)
    T = np.diag([1.0, 1e-4, 1e5])  # new units for the features: A -> T A T^-1, Z -> Z T
    assert scaled_norm(T @ A @ np.linalg.inv(T), Z @ T) == pytest.approx(direct, rel=1e-9)


def test_an_ill_conditioned_fit_is_regularised_and_logged(caplog):
    from omegaconf import OmegaConf

    from kcbf.pipeline.fit import conditioned_fit, scaled_norm

    Z, Zp = _collinear()
    fixed = {0: np.eye(3)[0]}

    def fit(r):
        return fit_edmd(Z, Zp, ridge=r, increment=False, fixed_rows=fixed)

    plain = fit(0.0)
    assert scaled_norm(plain, Z) > 1e3  # the premise: least squares blows up on the collinear pair
    cfg = OmegaConf.create({"edmd": {"max_scaled_norm": 100.0, "max_ridge": 1.0}})
    with caplog.at_level("WARNING", logger="kcbf.pipeline.fit"):
        A, info = conditioned_fit(cfg, fit, 0.0, Z)
    assert info["norm_A_scaled"] == pytest.approx(scaled_norm(A, Z), rel=1e-12)
    assert info["norm_A_scaled"] <= 100
    assert info["ridge_used"] > 0 and info["ridge_configured"] == 0.0
    assert "edmd.max_scaled_norm" in caplog.text and "refitting with ridge" in caplog.text
    # the regularised model still predicts: one step of x within 3 sigma of the noise
    pred = (Z @ A.T)[:, 1] / 1e3
    assert np.abs(pred - Zp[:, 1] / 1e3).max() < 0.05
    # a sane fit is left alone and nothing is logged
    caplog.clear()
    A2, info2 = conditioned_fit(cfg, lambda r: fit_edmd(Z[:, :2], Zp[:, :2], ridge=r, increment=False), 0.0,
                                Z[:, :2])
    assert "ridge_used" not in info2 and caplog.text == ""


def test_an_ill_conditioned_fit_beyond_the_largest_ridge_is_refused():
    from omegaconf import OmegaConf

    from kcbf.pipeline.fit import conditioned_fit

    Z, Zp = _collinear()
    cfg = OmegaConf.create({"edmd": {"max_scaled_norm": 100.0, "max_ridge": 1e-12}})
    with pytest.raises(ValueError, match=r"edmd\.max_scaled_norm"):
        conditioned_fit(cfg, lambda r: fit_edmd(Z, Zp, ridge=r, increment=False), 0.0, Z)
