"""bench/integrators.py, quadrotor part (the Table I reference integrators): the CasADi closed loop against
the torch model, CVODES and tight RK sensitivities against central finite differences of a tight flow, and the
default-tolerance RK45 (the ode45 analogue) against the tight flow. bench/ is not a package: the module is
loaded from its file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("casadi")

from kcbf.backup import HoverPD  # noqa: E402
from kcbf.systems import Quadrotor  # noqa: E402

BENCH = Path(__file__).resolve().parents[1] / "bench"
TS = 0.01
# the data box of conf/data/quadrotor_box.yaml
BOX_LO = np.array([-1, -1, 0.2, -np.pi / 6, -np.pi / 6, -np.pi / 12, -1, -1, -1, -np.pi / 12, -np.pi / 12,
                   -np.pi / 12, 450, 450, 450, 450], dtype=np.float64)
BOX_HI = np.array([1, 1, 2, np.pi / 6, np.pi / 6, np.pi / 12, 1, 1, 1, np.pi / 12, np.pi / 12, np.pi / 12,
                   550, 550, 550, 550], dtype=np.float64)


@pytest.fixture(scope="module")
def integ():
    spec = importlib.util.spec_from_file_location("bench_integrators", BENCH / "integrators.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def world():
    system = Quadrotor()
    return system, HoverPD(system)


def _box(n: int, seed: int, widen: float = 1.0) -> np.ndarray:
    mid, half = (BOX_LO + BOX_HI) / 2, widen * (BOX_HI - BOX_LO) / 2
    return mid + half * np.random.default_rng(seed).uniform(-1, 1, (n, 16))


def test_casadi_closed_loop_equals_torch(integ, world):
    """f_pi in CasADi = HoverPD.closed_loop (= system.xdot(x, pi(x))) to 1e-12 absolutely in the first 12
    components and relative to their magnitude in the rotor accelerations (~1e4 rad/s^2: ~1e-11), at states
    from a box twice the data box (angles to +-1 rad, rotor speeds 400..600), many with clamped voltages; the
    CasADi Jacobian against torch autograd."""
    system, backup = world
    X = _box(400, 1, widen=2.0)
    X[:, 3:5] = np.clip(X[:, 3:5], -1.0, 1.0)
    xt = torch.from_numpy(X)
    ref = backup.closed_loop(xt).numpy()
    assert torch.allclose(backup.closed_loop(xt), system.xdot(xt, backup(xt)), rtol=0, atol=0)
    V = backup(xt).numpy()
    assert ((V <= system.voltage_min) | (V >= system.voltage_max)).mean() > 0.1  # the clamp is exercised
    _, _, _, F, Jf = integ.quadrotor_closed_loop_casadi(system, backup)
    out = np.stack([np.asarray(F(x)).ravel() for x in X])
    scale = np.maximum(1.0, np.abs(ref).max(0))  # (16,)
    assert (np.abs(out - ref) / scale).max() <= 1e-12
    assert np.abs(out - ref)[:, :12].max() <= 1e-12  # all but the rotor accelerations: absolutely
    Jt = torch.func.vmap(torch.func.jacrev(lambda z: backup.closed_loop(z[None])[0]))(xt[:20]).numpy()
    Jc = np.stack([np.asarray(Jf(x)) for x in X[:20]])
    assert np.abs(Jc - Jt).max() <= 1e-10 * max(1.0, np.abs(Jt).max())


@pytest.fixture(scope="module")
def fd_reference(integ, world):
    """2 states between hover and the data box, K = 10: tight flow (K+1, 16) and its sensitivity by central
    differences of the tight flow (DOP853 at 1e-13), (K+1, 16, 16). No voltage saturates along these
    trajectories (checked), so the flow is smooth there and the differences are exact to ~1e-8."""
    system, backup = world
    hover = np.r_[0, 0, 1, np.zeros(9), np.full(4, system.hover_speed)]
    X = 0.7 * hover + 0.3 * _box(2, 2)
    K, out = 10, []
    for x0 in X:
        xs = integ.quadrotor_flow(system, backup, x0, K, TS, rtol=1e-13, atol=1e-13)
        V = backup(torch.from_numpy(xs)).numpy()
        assert ((V > system.voltage_min) & (V < system.voltage_max)).all()
        Q = np.empty((K + 1, 16, 16))
        for j in range(16):
            h = 1e-4 * max(1.0, abs(x0[j]))
            e = np.zeros(16)
            e[j] = h
            plus = integ.quadrotor_flow(system, backup, x0 + e, K, TS, rtol=1e-13, atol=1e-13)
            minus = integ.quadrotor_flow(system, backup, x0 - e, K, TS, rtol=1e-13, atol=1e-13)
            Q[:, :, j] = (plus - minus) / (2 * h)
        out.append((x0, xs, Q))
    return K, out


def test_cvodes_sensitivities_match_finite_differences(integ, world, fd_reference):
    """CasADi 'cvodes' (default tolerances) states and forward sensitivities against the tight flow and its
    central differences: Q to 1e-5 of each column's magnitude (entries reach ~400, e.g. d Omega / d phi)."""
    system, backup = world
    K, refs = fd_reference
    cv = integ.casadi_quadrotor(system, backup, K, TS, "cvodes")
    assert list(cv.ks) == list(range(K + 1))
    for x0, xs_ref, Q_ref in refs:
        xs, Q = cv(x0)
        assert xs.shape == (K + 1, 16) and Q.shape == (K + 1, 16, 16)
        assert np.all(np.abs(xs - xs_ref) <= 1e-5 * (1 + np.abs(xs_ref)))
        col = np.abs(Q_ref).max(axis=(0, 1))  # (16,)
        assert (np.abs(Q - Q_ref) / col).max() <= 1e-5


def test_tight_rk_and_casadi_rk_sensitivity_layout(integ, world, fd_reference):
    """rk45_quadrotor's [x; vec(Q)] bookkeeping (column-major vec) with a tight DOP853, and CasADi 'rk' with
    one and two RK4 steps per sample, against the same finite differences; the authors' 20-step 'rk' over
    K = 100 returns every 5th sample."""
    system, backup = world
    K, refs = fd_reference
    rk = integ.casadi_quadrotor(system, backup, K, TS, "rk", steps=2 * K)
    for x0, xs_ref, Q_ref in refs:
        col = np.abs(Q_ref).max(axis=(0, 1))
        xs, Q = integ.rk45_quadrotor(system, backup, x0, K, TS, rtol=1e-10, atol=1e-12, method="DOP853")
        assert np.abs(xs - xs_ref).max() <= 1e-8 * np.abs(xs_ref).max()
        assert (np.abs(Q - Q_ref) / col).max() <= 1e-6
        xs, Q = rk(x0)
        assert (np.abs(Q - Q_ref) / col).max() <= 1e-4  # RK4 at h = 5 ms: ~1.3e-5
    rk20 = integ.casadi_quadrotor(system, backup, 100, TS, "rk")
    assert rk20.steps == 20 and list(rk20.ks) == list(range(0, 101, 5))
    xs, Q = rk20(refs[0][0])
    assert xs.shape == (21, 16) and Q.shape == (21, 16, 16)
    with pytest.raises(ValueError, match="multiple or a divisor"):
        integ.casadi_quadrotor(system, backup, 100, TS, "rk", steps=30)


def test_rk45_default_tolerance_within_tolerance_of_tight_truth(integ, world):
    """RK45 at ode45's defaults (rtol 1e-3, atol 1e-6) over the 1 s horizon, at 3 data-box states: positions
    within atol + rtol max_k |p_k| of the tight truth, every state coordinate within 10 times that (global
    error is not bounded by the local tolerance; measured up to ~3x at 30 box states)."""
    system, backup = world
    for x0 in _box(3, 3):
        truth = integ.quadrotor_flow(system, backup, x0, 100, TS)
        xs, Q = integ.rk45_quadrotor(system, backup, x0, 100, TS)
        assert xs.shape == (101, 16) and Q.shape == (101, 16, 16)
        tol = 1e-6 + 1e-3 * np.abs(truth).max(0)  # (16,)
        err = np.abs(xs - truth).max(0)
        assert np.all(err[:3] <= tol[:3])
        assert np.all(err <= 10 * tol)
        np.testing.assert_array_equal(Q[0], np.eye(16))
