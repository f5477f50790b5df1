"""Fast numpy quadrotor (kcbf/systems/quadrotor_np.py), the hover backup's numpy law and Jacobian, and the
exact flow sensitivities of kcbf/backup/quadrotor_flow.py: against the torch model and torch.func.jacfwd of
`rollout_unchecked` (float64, explicit tolerances), against scipy's solve_ivp for the continuous closed loop,
and the fast path of `estimate_flow_gain` against its autograd path. States: the data box of
conf/data/quadrotor_box.yaml, a few near the ground (z in [0.045, 0.2], v_z < 0), and ones whose voltages
saturate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from scipy.integrate import solve_ivp

from kcbf import _jit
from kcbf.backup import HoverPD
from kcbf.backup.base import rollout_unchecked
from kcbf.backup.quadrotor_flow import backup_flow_sensitivity, continuous_flow_sensitivity
from kcbf.bounds.flow_gain import estimate_flow_gain
from kcbf.systems import DubinsCar, Quadrotor, quadrotor_kernels
from kcbf.systems.quadrotor_np import ground_effect_gain_np, rates_and_tangent_np, rates_np, world_step_np

TS, TS_INNER = 0.01, 1e-3
_BOX_YAML = Path(__file__).resolve().parents[1] / "kcbf" / "conf" / "data" / "quadrotor_box.yaml"
_BOX = yaml.safe_load(_BOX_YAML.read_text())
BOX_LO, BOX_HI = np.array(_BOX["omega_lo"], dtype=np.float64), np.array(_BOX["omega_hi"], dtype=np.float64)


def _box(n: int, seed: int) -> np.ndarray:
    return BOX_LO + (BOX_HI - BOX_LO) * np.random.default_rng(seed).random((n, 16))


def _near_ground(n: int, seed: int, z=(0.045, 0.2), vz=(-1.0, -0.05)) -> np.ndarray:
    x = _box(n, seed)
    rng = np.random.default_rng(seed + 1000)
    x[:, 2] = rng.uniform(*z, n)
    x[:, 8] = rng.uniform(*vz, n)
    return x


def _saturating() -> np.ndarray:
    """A state at which two voltages saturate (V1 above 14.8, V3 below 0.5): phi = 0.5, theta = 0.3,
    omega_x = 3 rad/s."""
    x = (BOX_LO + BOX_HI) / 2
    x[3], x[4], x[9] = 0.5, 0.3, 3.0
    return x[None].copy()


def _states(seed: int = 0) -> np.ndarray:
    return np.concatenate([_box(4, seed), _near_ground(3, seed), _saturating()])


@pytest.fixture(scope="module", params=[False, True], ids=["nominal", "ground_effect"])
def world(request):
    system = Quadrotor(ground_effect=request.param)
    return system, HoverPD(system)


def _rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


# ----------------------------------------------------------------------------------------------- the field
def test_rates_np_matches_torch(world):
    system, _ = world
    x = _states()
    u = np.random.default_rng(1).uniform(0.5, 14.8, (x.shape[0], 4))
    extra = np.random.default_rng(2).normal(0.0, 1.0, x.shape[0])
    xt, ut, et = (torch.from_numpy(a) for a in (x, u, extra))
    scale = np.abs(system._rates(xt, ut, None).numpy()).max(axis=0) + 1.0
    for args, targs in (((None, None), (None, None)), ((u, None), (ut, None)), ((u, extra), (ut, et))):
        got = rates_np(system, x, *args)
        ref = system._rates(xt, *targs).numpy()
        assert got.shape == (x.shape[0], 16) and got.dtype == np.float64
        assert (np.abs(got - ref) / scale).max() < 1e-14
    gam, slope = ground_effect_gain_np(system, np.array([0.03, 0.04, 0.05, 0.3]))
    np.testing.assert_allclose(gam, system.ground_effect_gain(torch.tensor([0.03, 0.04, 0.05, 0.3],
                                                                            dtype=torch.float64)).numpy(),
                               rtol=1e-14)
    assert slope[0] == 0.0 and np.all(slope[1:] < 0)


def test_rates_and_tangent_match_jacfwd(world):
    """J_x dx + J_u du against torch.func.jacfwd of the world field (ground effect as configured, a held
    noise force), and the field itself against `world_xdot`."""
    system, _ = world
    x = _states(3)
    B = x.shape[0]
    rng = np.random.default_rng(4)
    u = rng.uniform(0.5, 14.8, (B, 4))
    noise = rng.normal(0.0, 0.5, B)
    dx, du = rng.normal(size=(B, 16, 3)), rng.normal(size=(B, 4, 3))
    xt, ut, nt = (torch.from_numpy(a) for a in (x, u, noise))

    def field(xi, ui, ni):
        return system._rates(xi[None], ui[None], system._extra_thrust(xi[None], ni[None]))[0]

    Jx = torch.func.vmap(torch.func.jacfwd(field, argnums=0))(xt, ut, nt).numpy()
    Ju = torch.func.vmap(torch.func.jacfwd(field, argnums=1))(xt, ut, nt).numpy()
    xdot, dxdot = rates_and_tangent_np(system, x, u, dx, du, noise=noise)
    ref = torch.func.vmap(field)(xt, ut, nt).numpy()
    assert (np.abs(xdot - ref) / (np.abs(ref).max(axis=0) + 1.0)).max() < 1e-14
    want = np.einsum("bij,bjc->bic", Jx, dx) + np.einsum("bij,bjc->bic", Ju, du)
    assert dxdot.shape == (B, 16, 3)
    assert _rel(dxdot, want) < 1e-13
    # the full Jacobian, no input tangent; ground effect forced off matches world_xdot's Jacobian off
    _, J = rates_and_tangent_np(system, x, u, np.broadcast_to(np.eye(16), (B, 16, 16)).copy())
    Jw = torch.func.vmap(torch.func.jacfwd(lambda xi, ui: system.world_xdot(xi[None], ui[None])[0]))(xt, ut)
    assert _rel(J, Jw.numpy()) < 1e-14
    if system.ground_effect:
        assert np.abs(J[:7, 6:9, 2]).max() > 1e-3  # the z column of the ground effect is there
        _, J0 = rates_and_tangent_np(system, x, u, np.broadcast_to(np.eye(16), (B, 16, 16)).copy(),
                                     ground_effect=False)
        Jn = torch.func.vmap(torch.func.jacfwd(lambda xi, ui: system.xdot(xi[None], ui[None])[0]))(xt, ut)
        assert _rel(J0, Jn.numpy()) < 1e-14


@pytest.fixture(params=[True, False], ids=["compiled", "numpy"])
def step_path(request, monkeypatch):
    """`world_step_np` by its compiled kernel (`kcbf.systems.quadrotor_kernels`) or its numpy substeps."""
    if request.param and not _jit.ENABLED:
        pytest.skip("the compiled kernels are off (KCBF_JIT=0 or no numba)")
    monkeypatch.setattr(_jit, "ENABLED", request.param)
    return request.param


@pytest.mark.parametrize("dt", [1e-3, 2.5e-3, 1e-2])
def test_world_step_np_matches_step(world, dt, step_path):
    system, _ = world
    x = _states(5)
    u = np.random.default_rng(6).uniform(0.5, 14.8, (x.shape[0], 4))
    got = world_step_np(system, x, u, dt)
    ref = system.step(torch.from_numpy(x), torch.from_numpy(u), dt).numpy()
    assert (np.abs(got - ref) / (np.abs(ref) + 1.0)).max() < 1e-12
    # the held noise force: the draw of a noisy twin, replayed
    noisy = Quadrotor(ground_effect=system.ground_effect, thrust_noise=0.05, noise_seed=7)
    ref = noisy.step(torch.from_numpy(x), torch.from_numpy(u), dt).numpy()
    force = noisy.mass * 0.05 * np.clip(1 - x[:, 2], 0.0, None) * noisy._noise_xi.numpy()
    got = world_step_np(noisy, x, u, dt, noise=force)
    assert (np.abs(got - ref) / (np.abs(ref) + 1.0)).max() < 1e-12


@pytest.mark.skipif(not _jit.ENABLED, reason="the compiled kernels are off (KCBF_JIT=0 or no numba)")
def test_compiled_world_step_is_taken_and_equals_the_numpy_substeps(world, monkeypatch):
    """The kernel serves `world_step_np` (a spy counts its calls) and gives the numpy substeps' states to
    rounding: below the ground effect's floor z_min, on it and above, with and without a held noise force,
    one and several substeps, one state and a batch."""
    system, _ = world
    rng = np.random.default_rng(11)
    x = np.concatenate([_states(9), _near_ground(6, 12, z=(0.0, 0.06))])  # z from 0: the clamp at z_min
    x[-1, 2] = system.ground_effect_min_z
    u = rng.uniform(0.5, 14.8, (x.shape[0], 4))
    noise = rng.normal(0.0, 0.5, x.shape[0])
    calls = []
    kernel = quadrotor_kernels.world_step
    monkeypatch.setattr(quadrotor_kernels, "world_step", lambda *a: calls.append(1) or kernel(*a))
    for dt in (1e-3, 1e-2):
        for nz in (None, noise):
            for rows in (slice(0, 1), slice(None)):
                got = world_step_np(system, x[rows], u[rows], dt, None if nz is None else nz[rows])
                monkeypatch.setattr(_jit, "ENABLED", False)
                ref = world_step_np(system, x[rows], u[rows], dt, None if nz is None else nz[rows])
                monkeypatch.setattr(_jit, "ENABLED", True)
                assert got.shape == ref.shape and got.flags.c_contiguous
                assert (np.abs(got - ref) / (np.abs(ref) + 1.0)).max() < 1e-14, (dt, nz is None, rows)
    assert len(calls) == 8


def test_world_step_falls_back_to_numpy_when_the_kernel_cannot_compile(monkeypatch):
    """A compile error turns the kernels off for the process (saying why) and the numpy substeps answer."""
    numba = pytest.importorskip("numba")
    system = Quadrotor(ground_effect=True)
    x = _states(13)
    u = np.random.default_rng(14).uniform(0.5, 14.8, (x.shape[0], 4))
    monkeypatch.setattr(_jit, "ENABLED", False)
    ref = world_step_np(system, x, u, 1e-3)
    monkeypatch.setattr(_jit, "ENABLED", True)

    def broken(*args):
        raise numba.core.errors.TypingError("no implementation")

    monkeypatch.setattr(quadrotor_kernels, "world_step", broken)
    got = world_step_np(system, x, u, 1e-3)
    assert not _jit.ENABLED
    np.testing.assert_array_equal(got, ref)


def test_numpy_rollout_equals_the_torch_rollout_and_serves_the_pac_truth(world, monkeypatch):
    """`Quadrotor.step_np` (the capability) drives `rollout_np`, the sampled backup flow in numpy: equal to
    `rollout_unchecked` (10 samples of 10 inner steps; with thrust noise, two twins seeded alike draw the
    same), and `kcbf.bounds.pac.true_futures` takes it (the torch rollout is not called)."""
    from kcbf.backup import BrakeAndTurn
    from kcbf.backup.base import numpy_rollout_supported, rollout_np
    from kcbf.bounds import pac

    system, backup = world
    x = _near_ground(6, 9)
    ref = rollout_unchecked(system, backup, torch.from_numpy(x), TS_INNER, TS, 11).numpy()
    got = rollout_np(system, backup, x, TS_INNER, TS, 11)
    assert got.shape == (6, 11, 16) and (np.abs(got - ref) / (np.abs(ref) + 1.0)).max() < 1e-11
    twins = [Quadrotor(ground_effect=system.ground_effect, thrust_noise=0.5, noise_seed=3) for _ in range(2)]
    ref = rollout_unchecked(twins[0], HoverPD(twins[0]), torch.from_numpy(x), TS_INNER, TS, 6).numpy()
    got = rollout_np(twins[1], HoverPD(twins[1]), x, TS_INNER, TS, 6)
    assert (np.abs(got - ref) / (np.abs(ref) + 1.0)).max() < 1e-11
    quiet = rollout_np(system, backup, x, TS_INNER, TS, 6)
    assert np.abs(got - quiet).max() > 1e-6  # the noise was drawn, not dropped

    from kcbf.backup import base
    from kcbf.pipeline.coverage import backup_truth

    with monkeypatch.context() as m:  # the pac truth and the coverage truth both take the numpy path
        m.setattr(base, "rollout_unchecked", lambda *a, **k: pytest.fail("the torch rollout was used"))
        fut = pac.true_futures(backup, x, TS_INNER, TS, 10, (0, 1, 2), chunk=4)
        np.testing.assert_array_equal(fut, rollout_np(system, backup, x, TS_INNER, TS, 11)[..., :3])
        np.testing.assert_array_equal(backup_truth(system, backup, x, TS_INNER, TS, 10, chunk=4),
                                      rollout_np(system, backup, x, TS_INNER, TS, 11))

    car = DubinsCar()
    assert not numpy_rollout_supported(car, BrakeAndTurn(car))  # its own snap (the stop rule): torch
    xc = np.array([[0.1, -0.2, 0.3, 0.12], [0.0, 0.0, -1.0, -0.08]])
    np.testing.assert_array_equal(
        base.sampled_flow_np(car, BrakeAndTurn(car), xc, 0.02, 0.1, 4, chunk=1),
        rollout_unchecked(car, BrakeAndTurn(car), torch.from_numpy(xc), 0.02, 0.1, 4).numpy())
    np.testing.assert_array_equal(  # only the asked columns kept, in their order
        base.sampled_flow_np(car, BrakeAndTurn(car), xc, 0.02, 0.1, 4, chunk=1, components=(3, 0)),
        rollout_unchecked(car, BrakeAndTurn(car), torch.from_numpy(xc), 0.02, 0.1, 4).numpy()[..., [3, 0]])
    with pytest.raises(ValueError, match="x0"):
        base.sampled_flow_np(car, BrakeAndTurn(car), np.full((1, 4), np.nan), 0.02, 0.1, 4)
    with pytest.raises(ValueError, match="rollout_np: needs DubinsCar.step_np and a policy without its own"):
        rollout_np(car, BrakeAndTurn(car), np.zeros((1, 4)), 0.02, 0.1, 3)


# ----------------------------------------------------------------------------------------------- the backup
def test_hover_pd_np_matches_torch(world):
    system, policy = world
    x = np.concatenate([_states(8), _box(40, 9)])
    xt = torch.from_numpy(x)
    ref = policy(xt).numpy()
    np.testing.assert_allclose(policy.pi_np(x), ref, rtol=0, atol=1e-13)
    u, du = policy.pi_and_jacobian_np(x)
    np.testing.assert_allclose(u, ref, rtol=0, atol=1e-13)
    J = torch.func.vmap(torch.func.jacfwd(lambda xi: policy(xi[None])[0]))(xt).numpy()
    assert du.shape == (x.shape[0], 4, 16)
    np.testing.assert_allclose(du, J, rtol=0, atol=1e-12)
    sat = (ref <= system.voltage_min) | (ref >= system.voltage_max)
    assert sat[7].any()  # the explicit saturating state (last of _states)
    assert np.all(du[sat] == 0.0) and np.all(np.abs(du[~sat]).sum(axis=1) > 0)  # clamped rows: zero
    with pytest.raises(ValueError, match="shape"):
        policy.pi_np(x[:, :15])
    with pytest.raises(ValueError, match="NaN"):
        bad = x.copy()
        bad[0, 4] = np.nan
        policy.pi_and_jacobian_np(bad)


# ----------------------------------------------------------------------------------------------- ZOH flow
@pytest.fixture(scope="module")
def jacfwd_reference(world):
    """torch.func.jacfwd of rollout_unchecked, K = 5, at box / near-ground / saturating states."""
    system, policy = world
    x = np.concatenate([_box(2, 10), _near_ground(2, 11), _saturating()])
    xt = torch.from_numpy(x)

    def flow(x0):
        return rollout_unchecked(system, policy, x0[None], TS_INNER, TS, 6)[0]

    X = rollout_unchecked(system, policy, xt, TS_INNER, TS, 6).numpy()
    S = torch.func.vmap(torch.func.jacfwd(flow))(xt).numpy()
    return x, X, S


def test_backup_flow_sensitivity_equals_jacfwd(world, jacfwd_reference):
    system, policy = world
    x, Xr, Sr = jacfwd_reference
    X, S = backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 5)
    assert X.shape == (x.shape[0], 6, 16) and S.shape == (x.shape[0], 6, 16, 16)
    assert (np.abs(X - Xr) / (np.abs(Xr) + 1.0)).max() < 1e-12
    np.testing.assert_array_equal(S[:, 0], np.broadcast_to(np.eye(16), (x.shape[0], 16, 16)))
    for i in range(x.shape[0]):  # per state, relative to its own largest sensitivity
        assert _rel(S[i], Sr[i]) < 1e-8, i
    # chunking changes nothing but the rounding of the batched products
    X2, S2 = backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 5, chunk=2, progress=True)
    np.testing.assert_allclose(X2, X, rtol=1e-14, atol=0)
    assert _rel(S2, S) < 1e-13


def test_rk4_scheme_close_to_richardson(world):
    """One plain RK4 step per ts: S within 1e-5 relative (measured ~1e-8) away from the ground-effect floor
    (z stays above ground_effect_min_z: across the floor's kink both schemes are only first order)."""
    system, policy = world
    x = np.concatenate([_box(4, 12), _near_ground(2, 13, z=(0.12, 0.2), vz=(-0.3, -0.05)), _saturating()])
    X, S = backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 10)
    X4, S4 = backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 10, scheme="rk4")
    assert X[:, :, 2].min() > system.ground_effect_min_z
    for i in range(x.shape[0]):
        assert _rel(S4[i], S[i]) < 1e-5, i
    assert (np.abs(X4 - X) / (np.abs(X) + 1.0)).max() < 1e-5


def test_estimate_flow_gain_fast_path_matches_autograd():
    """The numpy fast path of estimate_flow_gain (HoverPD) against its autograd path (a HoverPD without the
    capability flow_sensitivity_np), K = 4; nominal model (the ground effect is covered by the jacfwd test
    above)."""
    system = Quadrotor()
    policy = HoverPD(system)

    class AutogradOnly(HoverPD):
        flow_sensitivity_np = None  # capability not offered: estimate_flow_gain falls back to autograd

    slow = AutogradOnly(system)
    states = torch.from_numpy(np.concatenate([_box(2, 14), _near_ground(1, 15), _saturating()]))
    coords, comps = tuple(range(16)), (0, 1, 2)
    fast = estimate_flow_gain(policy, states, TS_INNER, TS, 4, coords, comps)
    ref = estimate_flow_gain(slow, states, TS_INNER, TS, 4, coords, comps)
    assert fast.shape == (5, 16) and fast.dtype == torch.float64
    torch.testing.assert_close(fast, ref, rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------------------------- continuous
def _closed_loop_rhs(system, policy):
    def rhs(_t, y):
        x = y[None]
        return rates_np(system, x, policy.pi_np(x))[0]

    return rhs


def test_continuous_flow_matches_solve_ivp():
    """Nominal closed loop (no hold): states against DOP853 (rtol 1e-10) and sensitivities against central
    differences of that flow, with 16 RK4 substeps per Ts (RK4 converges at fourth order here: relative error
    in the body rates 1.7e-4 with 1 substep, 6e-7 with 4, 2e-9 with 16, over 0.1 s). Ground effect on the
    system is ignored."""
    system, system_ge = Quadrotor(), Quadrotor(ground_effect=True)
    policy = HoverPD(system)
    x = np.concatenate([_box(2, 16), _near_ground(1, 17, z=(0.15, 0.2), vz=(-0.3, -0.1))])
    x[:, 3:5] *= 0.3  # keep the voltages inside the clamp over the horizon (finite differences are smooth)
    x[:, 6:9] *= 0.3
    K = 10
    X, S = continuous_flow_sensitivity(system, policy, x, TS, K, substeps=16)
    Xg, Sg = continuous_flow_sensitivity(system_ge, HoverPD(system_ge), x, TS, K, substeps=16)
    np.testing.assert_array_equal(X, Xg)
    np.testing.assert_array_equal(S, Sg)
    rhs = _closed_loop_rhs(system, policy)
    t_eval = np.arange(K + 1) * TS

    def flow(x0):
        sol = solve_ivp(rhs, (0.0, K * TS), x0, method="DOP853", rtol=1e-10, atol=1e-10, t_eval=t_eval)
        return sol.y.T  # (K + 1, 16)

    V = policy.pi_np(x)
    assert np.all((V > system.voltage_min) & (V < system.voltage_max))
    for i in range(x.shape[0]):
        ref = flow(x[i])
        assert (np.abs(X[i] - ref) / (np.abs(ref) + 1.0)).max() < 1e-8
    # sensitivities of the first state by central differences (step ~1e-5 of each coordinate's scale)
    x0 = x[0]
    scale = np.where(np.arange(16) >= 12, 100.0, 1.0)
    fd = np.empty((K + 1, 16, 16))
    for j in range(16):
        e = np.zeros(16)
        e[j] = 1e-5 * scale[j]
        fd[:, :, j] = (flow(x0 + e) - flow(x0 - e)) / (2 * e[j])
    err = np.abs(S[0] - fd) * scale[None, None, :] / (scale[None, :, None])
    assert err.max() / (np.abs(S[0]) * scale[None, None, :] / scale[None, :, None]).max() < 1e-5


def test_continuous_fused_hover_equals_generic():
    """HoverPD's voltages fused into the polynomial kernel = the generic pi_and_jacobian_np path, with
    saturating voltages."""
    system = Quadrotor()
    policy = HoverPD(system)

    class Generic:  # any policy object with pi_and_jacobian_np
        def __init__(self, p):
            self.p = p

        def pi_and_jacobian_np(self, x):
            return self.p.pi_and_jacobian_np(x)

    for n_box in (3, 20):  # a few states (dense kernel weights) and more (segment sums)
        x = np.concatenate([_box(n_box, 18), _near_ground(1, 19), _saturating()])
        X, S = continuous_flow_sensitivity(system, policy, x, TS, 30)
        Xg, Sg = continuous_flow_sensitivity(system, Generic(policy), x, TS, 30)
        assert X.shape == (x.shape[0], 31, 16) and S.shape == (x.shape[0], 31, 16, 16)
        assert (np.abs(X - Xg) / (np.abs(X) + 1.0)).max() < 1e-12
        assert _rel(S, Sg) < 1e-12


# ----------------------------------------------------------------------------------------------- bad input
def test_bad_input_raises():
    system = Quadrotor()
    policy = HoverPD(system)
    x = _box(2, 20)
    with pytest.raises(ValueError, match="Quadrotor"):
        backup_flow_sensitivity(DubinsCar(), policy, x, TS_INNER, TS, 2)
    with pytest.raises(ValueError, match="pi_and_jacobian_np"):
        continuous_flow_sensitivity(system, object(), x, TS, 2)
    with pytest.raises(ValueError, match="shape"):
        backup_flow_sensitivity(system, policy, x[:, :15], TS_INNER, TS, 2)
    with pytest.raises(ValueError, match="float64"):
        continuous_flow_sensitivity(system, policy, x.astype(np.float32), TS, 2)
    bad = x.copy()
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        backup_flow_sensitivity(system, policy, bad, TS_INNER, TS, 2)
    with pytest.raises(ValueError, match="integer multiple"):
        backup_flow_sensitivity(system, policy, x, 3e-3, TS, 2)
    with pytest.raises(ValueError, match="scheme"):
        backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 2, scheme="euler")
    with pytest.raises(ValueError, match="chunk"):
        backup_flow_sensitivity(system, policy, x, TS_INNER, TS, 2, chunk=0)
    with pytest.raises(ValueError, match="K"):
        continuous_flow_sensitivity(system, policy, x, TS, -1)
    with pytest.raises(ValueError, match="substeps"):
        continuous_flow_sensitivity(system, policy, x, TS, 2, substeps=0)

    class Snapping(HoverPD):
        def snap(self, x, ts):
            return x

    with pytest.raises(ValueError, match="snap"):
        backup_flow_sensitivity(system, Snapping(system), x, TS_INNER, TS, 2)
    with pytest.raises(ValueError, match="shape"):
        rates_np(system, x, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        world_step_np(system, bad, np.zeros((2, 4)), 1e-3)
    with pytest.raises(ValueError, match="dt"):
        world_step_np(system, x, np.zeros((2, 4)), 0.0)
    with pytest.raises(ValueError, match="dx"):
        rates_and_tangent_np(system, x, None, np.zeros((2, 15, 3)))
    with pytest.raises(ValueError, match="Quadrotor"):
        rates_np(DubinsCar(), x)


@pytest.mark.parametrize("B", [2, 40])  # the dense product (B <= 16) and the gathered one
def test_flows_read_no_uninitialised_memory(monkeypatch, B):
    """Every numpy buffer the quadrotor flows allocate with np.empty is written before it is read: with
    np.empty returning NaN-filled memory (what a long-running process may find there), the nominal
    continuous flow, the ZOH backup flow and the world step give the same finite results as with fresh
    memory. (The polynomial kernel's workspace once left the ground-effect rows unset without the ground
    effect; 0 x NaN in its dense product made a prediction NaN in one full-suite run, 2026-12-21.)"""
    from _helpers import quad_starts

    rng = np.random.default_rng(4)
    x = quad_starts(rng, B)
    u = rng.uniform(0.5, 1.0, (B, 4))
    nominal, world = Quadrotor(), Quadrotor(ground_effect=True)
    backup = HoverPD(world)

    def run():
        return (*continuous_flow_sensitivity(nominal, backup, x, 0.01, 3),
                *backup_flow_sensitivity(world, backup, x, 1e-3, 0.01, 3),
                world_step_np(world, x, u, 1e-3), world_step_np(nominal, x, u, 1e-3))

    clean = run()
    empty = np.empty

    def poisoned(*args, **kwargs):
        a = empty(*args, **kwargs)
        if a.dtype.kind == "f":
            a.fill(np.nan)
        return a

    import kcbf.backup.quadrotor_flow as qf
    import kcbf.systems.quadrotor_np as qn

    qf._KERNELS.clear()  # new kernels and workspaces, built under the poisoned np.empty
    monkeypatch.setattr(np, "empty", poisoned)
    dirty = run()
    monkeypatch.setattr(np, "empty", empty)
    qf._KERNELS.clear()
    assert qn.np is np
    for a, b in zip(clean, dirty, strict=True):
        assert np.isfinite(a).all()
        np.testing.assert_array_equal(b, a)
