"""Dubins car dynamics, its zero-order-hold simulator and the brake-and-turn backup (SPEC §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from kcbf.backup import BrakeAndTurn
from kcbf.backup.base import rollout, rollout_unchecked
from kcbf.data import load_mat_trajectories
from kcbf.systems import DubinsCar
from kcbf.systems.dubins import _SMALL, _trig_integrals

TS, TS_INNER, N_SAMPLES = 0.1, 0.02, 16
F64 = torch.float64


@pytest.fixture(scope="module")
def car() -> DubinsCar:
    return DubinsCar()


@pytest.fixture(scope="module")
def backup(car) -> BrakeAndTurn:
    return BrakeAndTurn(car)


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=F64)


def _ode_step(x: np.ndarray, u: np.ndarray, dt: float, v_max: float) -> np.ndarray:
    """Independent reference: DOP853 on x_dot = f(x) + g(x) u with u held, then the speed clip."""

    def rhs(_t, y):
        return [y[2] * math.cos(y[3]), y[2] * math.sin(y[3]), u[0], u[1]]

    sol = solve_ivp(rhs, (0.0, dt), x, method="DOP853", rtol=1e-12, atol=1e-12)
    assert sol.success
    y = sol.y[:, -1].copy()
    y[2] = min(max(y[2], -v_max), v_max)
    return y


# ------------------------------------------------------------------------------------------- (a) data
def test_resimulates_authors_training_data(ref_dir, car, backup):
    ds = load_mat_trajectories(ref_dir / "dubin_train_data.mat")
    assert ds.x.shape == (200, N_SAMPLES, 4)
    assert ds.Ts == pytest.approx(TS, abs=1e-12)
    x0 = torch.from_numpy(ds.x[:, 0].copy())
    with torch.no_grad():
        sim = rollout(car, backup, x0, ts=TS_INNER, Ts=TS, n_samples=N_SAMPLES).numpy()
    err = np.abs(sim - ds.x).max()
    assert err < 1e-9, f"re-simulation differs from the stored data by {err:.3e}"


# ------------------------------------------------------------------------------------- (b) exact step
def _random_step_cases(rng: np.random.Generator, n: int):
    """States and inputs; yaw rates in three regimes: ~0, moderate, large."""
    x = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-0.15, 0.15, n),
                         rng.uniform(-8, 8, n)])
    a = rng.uniform(-0.3, 0.3, n)
    regime = np.arange(n) % 3
    r = np.where(regime == 0, rng.uniform(-1e-6, 1e-6, n),
                 np.where(regime == 1, rng.uniform(-math.pi, math.pi, n),
                          rng.choice([-1.0, 1.0], n) * rng.uniform(10.0, 100.0, n)))
    r[0] = 0.0  # exactly zero yaw rate
    return x, np.column_stack([a, r])


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_step_matches_ode_integration(car, dt):
    rng = np.random.default_rng(int(dt * 1000))
    x, u = _random_step_cases(rng, 60)
    x[1, 2], u[1, 0] = 0.149, 0.2  # saturates the speed within the step
    got = car.step(_t(x), _t(u), dt).numpy()
    ref = np.stack([_ode_step(x[i], u[i], dt, car.v_max) for i in range(len(x))])
    err = np.abs(got - ref).max(axis=1)
    assert err.max() < 1e-10, f"worst case {err.max():.3e} at x={x[err.argmax()]}, u={u[err.argmax()]}"
    assert got[1, 2] == car.v_max  # the clip is applied after the step


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_step_np_matches_the_torch_step_and_the_ode(car, dt):
    """The numpy step (the closed loop's world step) is `step` to rounding, and the ODE to 1e-10, across the
    series threshold (|r dt| around 2e-2) and with the speed saturated within the step."""
    rng = np.random.default_rng(7)
    x, u = _random_step_cases(rng, 80)
    x[1, 2], u[1, 0] = 0.149, 0.2
    u[2:12, 1] = np.linspace(-3e-2, 3e-2, 10) / dt  # both sides of the series threshold
    got = car.step_np(x, u, dt)
    want = car.step(_t(x), _t(u), dt).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    ref = np.stack([_ode_step(x[i], u[i], dt, car.v_max) for i in range(len(x))])
    assert np.abs(got - ref).max() < 1e-10
    assert got[1, 2] == car.v_max
    # one state at a time: the Python-float path (the closed loop's), the same numbers to rounding
    one = np.concatenate([car.step_np(x[i : i + 1], u[i : i + 1], dt) for i in range(len(x))])
    np.testing.assert_allclose(one, want, rtol=0, atol=1e-15)
    assert one[1, 2] == car.v_max


def test_step_np_of_one_state_where_python_floats_raise_gives_what_numpy_gives(car):
    """sin of an infinite heading raises in Python's math: the one-state step answers with numpy (NaN)."""
    x, u = np.array([[0.0, 0.0, 0.1, np.inf]]), np.array([[0.0, 0.0]])
    with np.errstate(invalid="ignore"):
        got = car.step_np(x, u, 0.02)
        want = car.step_np(np.repeat(x, 2, 0), np.repeat(u, 2, 0), 0.02)[:1]
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[0, 0]) and got[0, 3] == np.inf


def test_trig_integrals_numpy_and_torch_agree_to_the_bit():
    """One `_trig_integrals` serves `step` (torch) and `step_np` (numpy): the two modules give the same bits
    at 0, around the series switch `_SMALL` (one ulp either side), tiny, negative and large w."""
    eps = np.array([np.nextafter(_SMALL, 0), _SMALL, np.nextafter(_SMALL, 1), 1e-300, 1e-8, 1e-4])
    grid = np.concatenate([[0.0], eps, -eps, np.linspace(-0.05, 0.05, 101), np.linspace(-40, 40, 161),
                           [1e3, -1e6, 1e8]])
    with np.errstate(over="ignore"):  # the discarded series branch overflows w2**3 at w = 1e8
        got_np = _trig_integrals(grid, np)
    got_torch = _trig_integrals(torch.from_numpy(grid))
    for name, a, b in zip(("S1", "C1", "S2", "C2"), got_np, got_torch, strict=True):
        assert np.isfinite(a).all(), name
        assert np.array_equal(a, b.numpy()), name


def test_step_accurate_just_above_series_threshold(car):
    dt = 1.0
    w = np.array([1.05e-4, 1.5e-4, 2e-4, 3e-4, 5e-4])
    x = np.tile([0.3, -0.2, 0.1, 0.7], (len(w), 1))
    u = np.column_stack([np.full(len(w), -car.a_max), w / dt])
    got = car.step(_t(x), _t(u), dt).numpy()
    ref = np.stack([_ode_step(x[i], u[i], dt, car.v_max) for i in range(len(x))])
    assert np.abs(got - ref).max() < 1e-10


def test_step_is_batched_and_differentiable_at_zero_yaw_rate(car):
    x = _t([[0.1, 0.2, 0.1, 0.5]]).requires_grad_(True)
    u = _t([[0.05, 0.0]]).requires_grad_(True)
    out = car.step(x, u, 0.1)
    gx, gu = torch.autograd.grad(out[:, :2].sum(), (x, u))
    assert torch.isfinite(gx).all() and torch.isfinite(gu).all()
    # d(X+Y)/dr at r = 0: int_0^h (v + a t) t (-sin + cos)(theta) dt
    v, a, th, h = 0.1, 0.05, 0.5, 0.1
    expect = (v * h**2 / 2 + a * h**3 / 3) * (math.cos(th) - math.sin(th))
    assert float(gu[0, 1]) == pytest.approx(expect, abs=1e-14)


# ------------------------------------------------------------------------------------------ (c) f, g
def test_f_g_shapes_and_closed_form(car):
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=7), rng.normal(size=7), rng.uniform(-0.2, 0.2, 7),
                         rng.uniform(-10, 10, 7)])
    f = car.f(_t(x)).numpy()
    g = car.g(_t(x)).numpy()
    assert f.shape == (7, 4) and g.shape == (7, 4, 2)
    expect_f = np.column_stack([x[:, 2] * np.cos(x[:, 3]), x[:, 2] * np.sin(x[:, 3]),
                                np.zeros(7), np.zeros(7)])
    np.testing.assert_allclose(f, expect_f, rtol=0, atol=1e-15)
    G = np.zeros((4, 2))
    G[2, 0] = G[3, 1] = 1.0
    np.testing.assert_array_equal(g, np.broadcast_to(G, (7, 4, 2)))
    u = rng.normal(size=(7, 2))
    np.testing.assert_allclose(car.xdot(_t(x), _t(u)).numpy(), expect_f + u @ G.T, rtol=0, atol=1e-15)
    assert (car.n, car.m, car.position_coords) == (4, 2, (0, 1))
    assert (car.v_max, car.a_max, car.r_max) == (0.15, 0.1, math.pi)
    np.testing.assert_array_equal(car.u_max.numpy(), [0.1, math.pi])
    np.testing.assert_array_equal(car.u_min.numpy(), [-0.1, -math.pi])


@pytest.mark.parametrize("bad", [{"v_max": 0.0}, {"a_max": -1.0}, {"r_max": float("nan")},
                                 {"v_max": math.inf}])
def test_bad_constants_raise(bad):
    with pytest.raises(ValueError):
        DubinsCar(**bad)


def test_backup_policy_values(car, backup):
    x = _t([[0.0, 0.0, 0.15, 1.0], [1.0, 2.0, -0.075, -3.0], [0.0, 0.0, 0.0, 2.0]])
    u = backup(x).numpy()
    np.testing.assert_allclose(u, [[-0.1, math.pi], [0.1, math.pi / 2], [0.0, 0.0]], rtol=0, atol=1e-15)
    assert np.all(u >= car.u_min.numpy()) and np.all(u <= car.u_max.numpy())


# ------------------------------------------------------------------------------- (d) no chattering
def _check_stops_and_stays(car, backup, x0: torch.Tensor):
    with torch.no_grad():
        # resolution of the inner step: 40 samples of Ts = 0.1 s = 200 inner steps
        traj = rollout(car, backup, x0, ts=TS_INNER, Ts=TS_INNER, n_samples=40 * 5 + 1)
        coarse = rollout(car, backup, x0, ts=TS_INNER, Ts=TS, n_samples=41)
    torch.testing.assert_close(coarse, traj[:, ::5], rtol=0, atol=0)
    v = traj[:, :, 2]
    stopped = v == 0
    # every state stops within the backup horizon (16 samples = 1.6 s = 80 inner steps)
    bad = ~stopped[:, 16 * 5]
    assert not bool(bad.any()), f"never stopped from v0 = {x0[bad, 2].tolist()}; last speeds {v[bad][:, -4:]}"
    # once zero, exactly zero forever after
    first = stopped.float().argmax(1)
    after = torch.arange(v.shape[1])[None] >= first[:, None]
    assert bool((stopped == after).all()), "speed left zero after stopping"
    # the stopped state is a fixed point: nothing moves once v = 0
    rows, cols = torch.nonzero(after[:, :-1], as_tuple=True)  # times c >= stop
    torch.testing.assert_close(traj[rows, cols + 1], traj[rows, cols], rtol=0, atol=0)
    xs = traj[:, -1]
    assert bool((backup(xs) == 0).all()) and bool((backup.closed_loop(xs) == 0).all())
    torch.testing.assert_close(backup.snap(car.step(xs, backup(xs), TS_INNER), TS_INNER), xs, rtol=0, atol=0)
    return traj


def test_backup_stops_and_never_chatters_through_zero(car, backup):
    gen = torch.Generator().manual_seed(7)
    n = 400
    x0 = torch.empty(n, 4, dtype=F64)
    x0[:, :2] = 4 * torch.rand(n, 2, generator=gen, dtype=F64) - 2
    x0[:, 2] = car.v_max * (2 * torch.rand(n, generator=gen, dtype=F64) - 1)
    x0[:, 3] = 4 * math.pi * torch.rand(n, generator=gen, dtype=F64) - 2 * math.pi
    x0[:5, 2] = torch.tensor([car.v_max, -car.v_max, 0.0, 0.0016, -0.0007], dtype=F64)
    traj = _check_stops_and_stays(car, backup, x0)
    v = traj[:, :, 2]
    tol = TS_INNER * car.a_max / 2
    # from |v0| >= ts a_max / 2 the speed keeps the sign of v0 until it is exactly zero: no crossing
    big = x0[:, 2].abs() >= tol
    assert bool((v[big] * torch.sign(x0[big, 2:3]) >= 0).all())
    # from inside the snap band (0 < |v0| < tol; the snap rule is only applied after a step) the first full
    # brake overshoots once; it must still be at rest after two inner steps
    assert bool((v[~big, 2] == 0).all())


def test_backup_stops_from_speeds_on_the_snap_lattice(car, backup):
    v0 = torch.tensor([0.001 * k for k in range(-151, 152, 2)], dtype=F64)  # odd multiples of ts a_max / 2
    x0 = torch.zeros(len(v0), 4, dtype=F64)
    x0[:, 2] = v0.clamp(-car.v_max, car.v_max)
    _check_stops_and_stays(car, backup, x0)


def test_snap_threshold(car, backup):
    tol = TS_INNER * car.a_max / 2
    x = _t([[0, 0, 0.999 * tol, 0], [0, 0, -0.999 * tol, 0], [0, 0, 1.001 * tol, 0], [0, 0, -1.001 * tol, 0]])
    v = backup.snap(x, TS_INNER)[:, 2].numpy()
    np.testing.assert_array_equal(v, [0.0, 0.0, 1.001 * tol, -1.001 * tol])


# ---------------------------------------------------------------------------- (e) certified flow gains
def _random_states(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = torch.empty(n, 4, dtype=F64)
    x[:, :2] = 4 * torch.rand(n, 2, generator=gen, dtype=F64) - 2
    x[:, 2] = 0.15 * (2 * torch.rand(n, generator=gen, dtype=F64) - 1)
    x[:, 3] = 4 * math.pi * torch.rand(n, generator=gen, dtype=F64) - 2 * math.pi
    return x


def test_flow_gain_dominates_true_sensitivities(car, backup):
    K = 16
    times = torch.arange(K + 1, dtype=F64) * TS
    res = backup.flow_gain(times, (2, 3), (0, 1), ts=TS_INNER)
    assert res is not None
    G, jump = res
    assert G.shape == (K + 1, 2) and jump.shape == (K + 1,)
    assert bool((G[0] == 0).all()) and float(jump[0]) == 0.0 and bool((jump >= 0).all())

    x0 = _random_states(300, seed=1)
    x0[:6, 2] = torch.tensor([0.15, -0.15, 0.1499999, -0.1499999, 0.0751, 0.0032], dtype=F64)

    def flow(x):
        return rollout_unchecked(car, backup, x[None], TS_INNER, TS, K + 1)[0][:, :2]

    # exact sensitivities of the (piecewise smooth) sampled flow: autograd through the simulator
    jac = torch.func.vmap(torch.func.jacfwd(flow))(x0)  # (B, K+1, 2, 4)
    sens = torch.linalg.vector_norm(jac[..., [2, 3]], dim=2)  # (B, K+1, 2): ||dp_k/dv0||, ||dp_k/dtheta0||
    ratio = (sens / G.clamp(min=1e-300)).amax(0)
    assert bool((sens <= G[None] * (1 + 1e-12) + 1e-15).all()), f"largest sensitivity / gain per k:\n{ratio}"
    # the certificate is not vacuous: it is attained within a factor 1.5 at k = 1..4
    assert bool((ratio[1:5] > 1 / 1.5).all())

    # central differences agree with autograd away from the kinks of the stop rule
    # (v0 within 1e-5 of an odd multiple of ts*a_max/2, or at v0 = 0, where the flow jumps)
    h = 1e-7
    dv = backup.system.a_max * TS_INNER  # speed lost per inner step; kinks at |v0| = (m + 1/2) dv
    frac = torch.remainder(x0[:, 2].abs() / dv, 1.0)
    smooth = ((frac - 0.5).abs() * dv > 1e-5) & (x0[:, 2].abs() > 1e-5)
    assert int(smooth.sum()) > 250
    fd = []
    with torch.no_grad():
        for j in (2, 3):
            e = torch.zeros(4, dtype=F64)
            e[j] = h
            plus = rollout(car, backup, x0 + e, TS_INNER, TS, K + 1)[:, :, :2]
            minus = rollout(car, backup, x0 - e, TS_INNER, TS, K + 1)[:, :, :2]
            fd.append(torch.linalg.vector_norm((plus - minus) / (2 * h), dim=2))
    fd = torch.stack(fd, -1)
    torch.testing.assert_close(fd[smooth], sens[smooth], rtol=0, atol=1e-6)
    assert bool((fd[smooth] <= G[None] + 1e-6).all())


def test_certified_region(backup):
    x = _t([[0, 0, 0.15, 0], [0, 0, -0.15, 0], [0, 0, 0.1500001, 0], [0, 0, -0.2, 0]])
    np.testing.assert_array_equal(backup.certified_region(x).numpy(), [True, True, False, False])
