"""The certified k-step error bound (SPEC §1.4) on the Dubins car, checked against an independent
integrator."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from kcbf.backup import BackupPolicy, BrakeAndTurn
from kcbf.backup.base import rollout
from kcbf.bounds.build import build_error_bound
from kcbf.data import collect_backup_data
from kcbf.dictionaries import dubins_dictionary
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.systems import DubinsCar, SE2Symmetry, TranslationSymmetry

F64 = torch.float64
K, TS, TS_INNER = 16, 0.1, 0.02
OMEGA_LO = [-1.6, -1.0, 0.0, 0.0]
OMEGA_HI = [1.6, 1.0, 0.15, 2 * math.pi]
INTEGRATOR_TOL = 1e-9  # the reference integration is accurate to ~1e-13 (checked below against rollout)


# --------------------------------------------------------------------------------- independent truth
def zoh_reference(x0: np.ndarray, n_samples: int = K + 1, ts: float = TS_INNER, Ts: float = TS,
                  v_max: float = 0.15, a_max: float = 0.1, r_max: float = math.pi) -> np.ndarray:
    """The backup closed loop integrated by scipy, independently of kcbf: every inner step holds
    u = pi(x) = [-a_max sign v, |v| r_max / v_max] over ts and integrates x_dot = f(x) + g(x) u with DOP853
    (rtol = atol = 1e-11), then clips |v| <= v_max and applies the stop rule |v| < ts a_max / 2 -> 0, as the
    simulator does. All states are integrated at once as one stacked ODE (vectorised: ~0.1 s for 1,200
    states). Returns (B, n_samples, 4) sampled every Ts."""
    n_inner = int(round(Ts / ts))
    x = np.array(x0, dtype=np.float64)
    B = x.shape[0]
    out = [x.copy()]
    for _ in range(n_samples - 1):
        for _ in range(n_inner):
            v = x[:, 2]
            a = -a_max * np.sign(v)
            r = np.abs(v) * (r_max / v_max)

            def rhs(_t, y, a=a, r=r):
                y = y.reshape(B, 4)
                return np.stack((y[:, 2] * np.cos(y[:, 3]), y[:, 2] * np.sin(y[:, 3]), a, r), axis=1).ravel()

            sol = solve_ivp(rhs, (0.0, ts), x.ravel(), method="DOP853", rtol=1e-11, atol=1e-11)
            assert sol.success
            x = sol.y[:, -1].reshape(B, 4).copy()
            x[:, 2] = np.clip(x[:, 2], -v_max, v_max)
            x[:, 2] = np.where(np.abs(x[:, 2]) < ts * a_max / 2, 0.0, x[:, 2])
        out.append(x.copy())
    return np.stack(out, axis=1)


def _uniform(lo, hi, n: int, seed: int) -> torch.Tensor:
    lo_t, hi_t = torch.tensor(lo, dtype=F64), torch.tensor(hi, dtype=F64)
    gen = torch.Generator().manual_seed(seed)
    return lo_t + (hi_t - lo_t) * torch.rand(n, 4, generator=gen, dtype=F64)


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def setup():
    car = DubinsCar()
    policy = BrakeAndTurn(car)
    data = collect_backup_data(car, policy, OMEGA_LO, OMEGA_HI, 400, 33, Ts=TS, ts=TS_INNER, seed=0,
                               progress=False)
    d = dubins_dictionary()
    X, Xp = data.pairs()
    A = fit_edmd(d.forward_np(X), d.forward_np(Xp), ridge=1e-9, increment=True, fixed_rows={0: np.eye(21)[0]})
    model = KoopmanModel(d, torch.from_numpy(A), K)
    bounds = {
        "se2": build_error_bound(model, data, policy, SE2Symmetry(4, (0, 1), heading=3), ts=TS_INNER),
        "translation": build_error_bound(
            model, data, policy, TranslationSymmetry(4, (0, 1), periods={3: 2 * math.pi}), ts=TS_INNER),
    }
    return {"car": car, "policy": policy, "data": data, "model": model, "bounds": bounds}


@pytest.fixture(scope="module")
def hidden():
    """Fresh states (seeds unrelated to the data's) in Omega and far outside it, with their true futures."""
    x_in = _uniform(OMEGA_LO, OMEGA_HI, 1000, seed=12345)
    x_out = _uniform([-50.0, -50.0, -0.15, -20.0], [50.0, 50.0, 0.0, 20.0], 200, seed=54321)
    truth = zoh_reference(torch.cat([x_in, x_out]).numpy())
    return {"in": (x_in, truth[:1000]), "out": (x_out, truth[1000:])}


def _position_error(model: KoopmanModel, x: torch.Tensor, truth: np.ndarray):
    xs, _ = model.predict(x, with_sensitivity=False)
    err = np.linalg.norm(truth[:, :, :2] - xs[:, :, :2].numpy(), axis=-1)  # (B, K+1)
    return xs, err


# ------------------------------------------------------------------------------------------- checks
def test_reference_integrator_agrees_with_rollout(setup, hidden):
    for x, truth in hidden.values():
        sim = rollout(setup["car"], setup["policy"], x, TS_INNER, TS, K + 1).numpy()
        err = np.abs(sim - truth).max()
        assert err < 1e-9, f"kcbf rollout vs scipy ZOH: {err:.3e}"  # measured 1.8e-13


def test_bound_is_certified_and_uses_data(setup):
    for b in setup["bounds"].values():
        assert b.gains_certified
        assert b.K == K and b.components == (0, 1)
        # every trajectory ends at rest (an absorbing state), so every recorded sample is an anchor
        assert np.all(setup["data"].x[:, -1, 2] == 0)
        assert b.anchors.shape[0] == 400 * 33
    assert setup["bounds"]["se2"].dcoords == [2]
    assert setup["bounds"]["translation"].dcoords == [2, 3]


@pytest.mark.parametrize("kind, median_ceiling, max_ceiling", [
    ("se2", 2e-3, 1e-2),  # measured: median 0.33 mm, max 3.1 mm
    ("translation", 2e-2, 0.15),  # measured: median 6.6 mm, max 6.3 cm
])
def test_coverage_in_omega(setup, hidden, kind, median_ceiling, max_ceiling):
    bound = setup["bounds"][kind]
    x, truth = hidden["in"]
    xs, err = _position_error(setup["model"], x, truth)
    e, info = bound.evaluate(x, xs)
    e = e.numpy()
    assert e.shape == (1000, K + 1)
    assert bool(info["in_region"].all()) and np.all(np.isfinite(e))
    covered = np.all(e >= err - INTEGRATOR_TOL, axis=1)
    slack = (e - err)[:, 1:] / np.maximum(e[:, 1:], 1e-300)
    med, mx = float(np.median(e[:, K])), float(e[:, K].max())
    print(f"\n[{kind}] in Omega: coverage {covered.mean():.1%} of 1000 jointly over k = 0..{K}; "
          f"bound at k = {K}: median {1e3 * med:.3f} mm, max {1e3 * mx:.3f} mm; "
          f"true error at k = {K}: median {1e3 * np.median(err[:, K]):.3f} mm, "
          f"max {1e3 * err[:, K].max():.3f} mm; "
          f"smallest relative slack (k >= 1) {slack.min():.3f}")
    assert covered.all(), f"{(~covered).sum()} states not covered, e.g. x = {x[~covered][0].tolist()}"
    assert np.abs(e[:, 0]).max() <= 1e-12  # the present position is known exactly
    assert med < median_ceiling and mx < max_ceiling


@pytest.mark.parametrize("kind", ["se2", "translation"])
def test_coverage_outside_omega(setup, hidden, kind):
    """X, Y in [-50, 50], theta in [-20, 20], v in [-0.15, 0]: no data there, the bound must still hold."""
    bound = setup["bounds"][kind]
    x, truth = hidden["out"]
    xs, err = _position_error(setup["model"], x, truth)
    e, info = bound.evaluate(x, xs)
    e = e.numpy()
    assert bool(info["in_region"].all()) and np.all(np.isfinite(e))
    covered = np.all(e >= err - INTEGRATOR_TOL, axis=1)
    print(f"\n[{kind}] outside Omega: coverage {covered.mean():.1%} of 200; bound at k = {K}: median "
          f"{np.median(e[:, K]):.4f} m, max {e[:, K].max():.4f} m; "
          f"true error median {np.median(err[:, K]):.4f} m; "
          f"flagged far from data {float(info['far_from_data'].float().mean()):.0%}")
    assert covered.all(), f"{(~covered).sum()} states not covered, e.g. x = {x[~covered][0].tolist()}"
    assert np.abs(e[:, 0]).max() <= 1e-12


@pytest.mark.parametrize("kind", ["se2", "translation"])
def test_speed_beyond_v_max_is_not_certified(setup, kind):
    bound = setup["bounds"][kind]
    x = torch.tensor([[0.0, 0.0, 0.16, 1.0], [0.3, -0.2, -0.2, 4.0], [1.0, 1.0, 1.0, 0.0],
                      [0.0, 0.0, 0.15, 1.0], [0.0, 0.0, -0.15, 1.0]], dtype=F64)
    xs, _ = setup["model"].predict(x, with_sensitivity=False)
    e, info = bound.evaluate(x, xs)
    np.testing.assert_array_equal(info["in_region"].numpy(), [False, False, False, True, True])
    assert bool(torch.isinf(e[:3]).all()) and bool((e[:3] > 0).all())
    assert bool(torch.isfinite(e[3:]).all())


def test_far_from_data_is_flagged_and_costs_bound(setup):
    """Translation symmetry: distances are taken in (v, theta). The data only hold v >= 0, so reversing
    states (v = -0.1) are >= 0.1 from every anchor in v, while their mirror images (v = +0.1) lie in the data.
    (v = 0 cannot be made far from data with this backup: every recorded window ends at rest, and stopped
    states are absorbing anchors at every heading.)"""
    bound = setup["bounds"]["translation"]
    model = setup["model"]
    base = _uniform([-1.6, -1.0, 0.0, 0.0], [1.6, 1.0, 0.0, 2 * math.pi], 100, seed=999)
    near, far = base.clone(), base.clone()
    near[:, 2], far[:, 2] = 0.1, -0.1
    e_near, i_near = bound.evaluate(near, model.predict(near, with_sensitivity=False)[0])
    e_far, i_far = bound.evaluate(far, model.predict(far, with_sensitivity=False)[0])
    mu_near, mu_far = i_near["mu"].numpy(), i_far["mu"].numpy()
    gain_v = bound.gains[K, 0]
    assert np.all(mu_far >= 0.1 * gain_v * (1 - 1e-12))  # mu is measured in metres of bound at k = K
    assert mu_near.max() < 0.1 * mu_far.min()
    ratio = e_far[:, K] / e_near[:, K]
    print(f"\n[translation] v = -0.1 vs +0.1: mu {np.median(mu_far):.3f} vs {np.median(mu_near):.4f} m; "
          f"bound at k = {K} median {float(e_far[:, K].median()):.4f} "
          f"vs {float(e_near[:, K].median()):.4f} m")
    assert bool((ratio > 1).all()) and float(ratio.median()) > 5
    # the default margin (5 cm) already flags them; a threshold just below mu flags exactly them
    assert bool(i_far["far_from_data"].all()) and not bool(i_near["far_from_data"].any())
    b = copy.copy(bound)
    b.ood_distance = 0.99 * float(mu_far.min())
    _, i_far2 = b.evaluate(far, model.predict(far, with_sensitivity=False)[0])
    _, i_near2 = b.evaluate(near, model.predict(near, with_sensitivity=False)[0])
    assert bool(i_far2["far_from_data"].all()) and not bool(i_near2["far_from_data"].any())
    b.ood_distance = 1.01 * float(mu_far.max())
    _, i_far3 = b.evaluate(far, model.predict(far, with_sensitivity=False)[0])
    assert not bool(i_far3["far_from_data"].any())
    # and the truth is still covered far from data
    truth = zoh_reference(far.numpy())
    _, err = _position_error(model, far, truth)
    assert np.all(e_far.numpy() >= err - INTEGRATOR_TOL)


@pytest.mark.parametrize("kind", ["se2", "translation"])
def test_prop2_covers_and_is_much_looser(setup, hidden, kind):
    bound = setup["bounds"][kind]
    model = setup["model"]
    for where in ("in", "out"):
        x, truth = hidden[where]
        xs, err = _position_error(model, x, truth)
        e = bound.evaluate(x, xs)[0].numpy()
        p2 = bound.prop2(x).numpy()
        assert p2.shape == (x.shape[0], K + 1)
        assert np.all(p2 >= err - INTEGRATOR_TOL), f"Proposition 2 misses the truth ({where} Omega)"
        ratio = float(np.median(p2[:, K] / e[:, K]))
        print(f"\n[{kind}] {where} Omega: Prop. 2 at k = {K}: median {np.median(p2[:, K]):.1f} m "
              f"(nearest-anchor bound x{ratio:.3g})")
        assert ratio > 100
    # the pieces of Prop. 2 are the documented constants
    p = bound.prop2_data
    assert p["eps_max"] > 0 and p["L"] > 1 and p["norms"].shape == (K + 1,)
    np.testing.assert_allclose(p["norms"][0], 1.0, rtol=0, atol=1e-14)


class _UncertifiedBrakeAndTurn(BrakeAndTurn):
    """The same backup, but offering no certified gains (the base-class default), so the bound has to fall
    back to `estimate_flow_gain`."""

    name = "brake_and_turn_uncertified"

    def flow_gain(self, *args, **kwargs):
        return BackupPolicy.flow_gain(self, *args, **kwargs)  # the contract's default: None


def test_bound_falls_back_to_estimated_gains(setup):
    car = setup["car"]
    policy = _UncertifiedBrakeAndTurn(car)
    assert policy.flow_gain(torch.arange(K + 1, dtype=F64) * TS, (2,), (0, 1)) is None
    data = collect_backup_data(car, policy, OMEGA_LO, OMEGA_HI, 30, K + 1, Ts=TS, ts=TS_INNER, seed=3,
                               progress=False)
    # bound.certifier=policy: the policy's proof or none (auto would certify this loop by intervals, as
    # tests/test_certificates.py does for the Dubins car)
    bound = build_error_bound(setup["model"], data, policy, SE2Symmetry(4, (0, 1), heading=3), ts=TS_INNER,
                              certifier="policy")
    assert not bound.gains_certified
    certified = setup["bounds"]["se2"].gains
    assert bound.gains.shape == certified.shape and np.all(np.isfinite(bound.gains))
    ratio = bound.gains[1:] / certified[1:]
    assert np.all(ratio > 0.5) and np.all(ratio < 2.0)  # an estimate of the same quantity
