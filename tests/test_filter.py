"""RobustCBFFilter: constraint assembly, certification semantics, fallbacks, backends, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kcbf import load_controller
from kcbf.safety.barriers import CircleObstacle, obstacles_from_list
from kcbf.safety.filter import RobustCBFFilter
from kcbf.safety.qp import QPResult


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


OBS = [CircleObstacle(0.5, 0.0, 0.05)]


def _random_states(n, seed):
    rng = np.random.default_rng(seed)
    return np.c_[
        rng.uniform(0.0, 0.4, n),
        rng.uniform(-0.15, 0.15, n),
        rng.uniform(0.0, 0.15, n),
        rng.uniform(-np.pi, np.pi, n),
    ]


def test_constraint_rows_match_hand_computation(ctrl):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    x = np.array([0.2, 0.03, 0.12, 0.1])
    u0 = np.array([0.05, 0.0])
    f(x, u0)
    G, b = f._G, f._b  # rows after scaling
    xs, Q = ctrl.predict(torch.tensor(x)[None])
    e = ctrl.error_bound(torch.tensor(x)[None])[0].numpy()
    xs, Q = xs[0].numpy(), Q[0].numpy()
    gmat = ctrl.system.g(torch.tensor(x)[None])[0].numpy()
    ub = ctrl.backup(torch.tensor(x)[None])[0].numpy()
    margin = ctrl.system.max_speed * ctrl.Ts / 2
    for k in (0, 5, ctrl.K):
        rho = 0.0 if k == 0 else e[k] + margin
        d = xs[k, :2] - np.array([0.5, 0.0])
        h = d @ d - (0.05 + rho) ** 2
        a = 2 * d @ Q[k, :2, :] @ gmat
        rhs = a @ ub - 2.0 * h
        s = max(np.linalg.norm(a), f.row_floor)
        np.testing.assert_allclose(G[k], a / s, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(b[k], rhs / s, rtol=1e-10, atol=1e-12)


def test_backup_input_is_feasible_when_certified(ctrl):
    """Prop. 1: if every robust barrier along the predicted backup is >= 0, u = pi(x) satisfies all rows."""
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    checked = 0
    for x in _random_states(200, 1):
        _, info = f(x, np.zeros(2))
        if info.min_robust_h >= 0:
            ub = ctrl.backup(torch.tensor(x)[None])[0].numpy()
            assert np.all(f._G @ ub - f._b >= -1e-9)
            assert not info.fallback
            checked += 1
    assert checked > 50


def test_uncertifiable_state_falls_back_to_backup(ctrl):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    # heading straight into the obstacle at full speed, 2 cm away: no input can keep the backup clear
    x = np.array([0.43, 0.0, 0.15, 0.0])
    u, info = f(x, np.array([0.1, 0.0]))
    ub = ctrl.backup(torch.tensor(x)[None])[0].numpy()
    assert info.fallback and "not certified" in info.reason and info.min_robust_h < 0
    np.testing.assert_allclose(u, ub)


def test_out_of_region_state_falls_back_and_says_so(ctrl):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    x = np.array([0.0, 0.0, 0.3, 0.0])  # |v| > v_max: the flow gains are not certified there
    u, info = f(x, np.zeros(2))
    assert info.fallback and not info.in_region and "certified region" in info.reason
    assert np.all(np.isfinite(u))


def test_nominal_input_passes_when_safe(ctrl):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    x = np.array([-1.0, 0.5, 0.1, np.pi])  # driving away from the obstacle
    u0 = np.array([0.02, 0.3])
    u, info = f(x, u0)
    assert not info.fallback
    np.testing.assert_allclose(u, u0, atol=1e-6)


def test_backends_agree(ctrl):
    fa = RobustCBFFilter(ctrl, OBS, alpha=2.0, backend="clarabel")
    fb = RobustCBFFilter(ctrl, OBS, alpha=2.0, backend="cvxpy")
    rng = np.random.default_rng(3)
    n_cmp = 0
    for x in _random_states(25, 2):
        u0 = rng.uniform(ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy())
        ua, ia = fa(x, u0)
        ub, ib = fb(x, u0)
        assert ia.fallback == ib.fallback
        if not ia.fallback:
            np.testing.assert_allclose(ua, ub, atol=1e-6)
            n_cmp += 1
    assert n_cmp > 10


@pytest.mark.parametrize("fault", ["raise", "nan", "not_ok"])
def test_solver_faults_fall_back(ctrl, monkeypatch, fault):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)

    def broken(G, b, u0):
        if fault == "raise":
            raise RuntimeError("solver exploded")
        if fault == "nan":
            return QPResult(np.array([np.nan, 0.0]), 0.0, "solved", True, 1e-4, np.zeros(len(b), bool))
        return QPResult(None, np.nan, "not_solved: MaxIterations", False, 1e-4, np.zeros(len(b), bool))

    monkeypatch.setattr(f.qp, "solve", broken)
    x = np.array([0.2, 0.0, 0.1, 0.0])
    if fault == "raise":
        with pytest.raises(RuntimeError):  # the QP object itself never raises; a foreign raise is not hidden
            f(x, np.zeros(2))
        return
    u, info = f(x, np.zeros(2))
    assert np.all(np.isfinite(u))
    assert info.fallback
    assert ("QP failed" if fault == "not_ok" else "non-finite") in info.reason


@pytest.mark.parametrize(
    "x,u0,match",
    [
        (np.array([0.0, 0.0, np.nan, 0.0]), np.zeros(2), "NaN"),
        (np.array([0.0, 0.0, 0.1]), np.zeros(2), "shape"),
        (np.array([0.0, 0.0, 0.1, 0.0], dtype=np.float32), np.zeros(2), "float64"),
        (np.array([0.0, 0.0, 0.1, 0.0]), np.array([np.inf, 0.0]), "u0"),
        (np.array([0.0, 0.0, 0.1, 0.0]), np.zeros(3), "u0"),
    ],
)
def test_bad_input_raises(ctrl, x, u0, match):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    with pytest.raises(ValueError, match=match):
        f(x, u0)


def test_bad_construction(ctrl):
    with pytest.raises(ValueError, match="alpha"):
        RobustCBFFilter(ctrl, OBS, alpha=-1.0)
    with pytest.raises(ValueError, match="ood"):
        RobustCBFFilter(ctrl, OBS, ood="ignore")
    with pytest.raises(ValueError, match="obstacles"):
        obstacles_from_list([[0.0, 0.0]])
    with pytest.raises(ValueError, match="r > 0"):
        obstacles_from_list([[0.0, 0.0, -1.0]])


def test_slow_solver_misses_deadline_and_falls_back(ctrl, monkeypatch):
    import time as _time

    f = RobustCBFFilter(ctrl, OBS, alpha=2.0, deadline=0.005)
    real = f.qp.solve

    def slow(G, b, u0):
        res = real(G, b, u0)
        _time.sleep(0.01)
        res.solve_time = 0.01
        return res

    monkeypatch.setattr(f.qp, "solve", slow)
    u, info = f(np.array([0.2, 0.0, 0.1, 0.0]), np.zeros(2))
    assert info.fallback and "deadline" in info.reason
    assert np.all(np.isfinite(u))


def test_ood_refuse_policy(ctrl):
    from kcbf.systems import DubinsCar  # noqa: F401  (documentation of the system in use)

    f = RobustCBFFilter(ctrl, OBS, alpha=2.0, ood="refuse")
    f.ctrl.bound.ood_distance, saved = -1.0, f.ctrl.bound.ood_distance  # every state counts as far
    try:
        u, info = f(np.array([-1.0, 0.5, 0.1, np.pi]), np.array([0.02, 0.3]))
    finally:
        f.ctrl.bound.ood_distance = saved
    assert info.far_from_data and info.fallback and "far from the training data" in info.reason


def test_wound_up_heading_predicts_as_its_wrapped_twin(ctrl):
    """The flow is 2 pi periodic in theta, the paper's lift is not (theta is a feature): a heading wound up
    by many turns is predicted from its twin near the data, so any two windings give the same prediction,
    bound and filter input, close to those of the heading inside the data (to the lift's own
    non-periodicity), where the unwrapped lift drifts by millimetres."""
    rng = np.random.default_rng(4)
    x = np.c_[
        rng.uniform(-0.6, 0.3, 20),
        rng.uniform(-0.2, 0.2, 20),
        rng.uniform(0, 0.15, 20),
        rng.uniform(0, 2 * np.pi, 20),
    ]
    t1 = rng.integers(300, 500, 20) * rng.choice([-1, 1], 20)
    t2 = t1 + rng.integers(3, 50, 20)
    w1, w2 = x.copy(), x.copy()
    w1[:, 3] += 2 * np.pi * t1
    w2[:, 3] += 2 * np.pi * t2
    x1, Q1, e1, _ = ctrl.step_quantities(w1)
    x2, Q2, e2, _ = ctrl.step_quantities(w2)
    np.testing.assert_allclose(x2[..., :3], x1[..., :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        x2[..., 3] - x1[..., 3], np.broadcast_to(2 * np.pi * (t2 - t1)[:, None], (20, 17)), rtol=0, atol=1e-8
    )
    np.testing.assert_allclose(Q2, Q1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(e2, e1, rtol=0, atol=1e-9)
    xt, _ = ctrl.predict(torch.from_numpy(w1))  # the torch path wraps the same way
    np.testing.assert_allclose(xt.numpy(), x1, rtol=0, atol=1e-9)
    xs, _, e, _ = ctrl.step_quantities(x)
    raw, _ = ctrl.model.predict_np(w1)  # the lift without the wrap
    assert np.abs(x1[..., :2] - xs[..., :2]).max() < 1e-4
    assert np.abs(raw[..., :2] - xs[..., :2]).max() > 1e-3
    assert np.abs(e1 - e).max() < 1e-4
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0)
    for a, b in zip(w1, w2, strict=True):
        ua, ia = f(a, np.array([0.05, 0.0]))
        ub, ib = f(b, np.array([0.05, 0.0]))
        assert ia.fallback == ib.fallback
        np.testing.assert_allclose(ub, ua, rtol=0, atol=1e-9)


def test_headings_near_the_data_are_left_alone(ctrl):
    x = np.array([[-0.5, 0.0, 0.1, -2.0], [-0.5, 0.0, 0.1, 8.0], [-0.5, 0.0, 0.1, 0.3]])
    xs, Q = ctrl.model.predict_np(x)
    xw, Qw, _, _ = ctrl.step_quantities(x)
    np.testing.assert_array_equal(xw, xs)
    np.testing.assert_array_equal(Qw, Q)
