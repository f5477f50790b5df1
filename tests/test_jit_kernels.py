"""The compiled one-state kernels (`kcbf._jit`) against the numpy paths they replace and against closed forms.

Each kernel is checked on seeded states in float64: the lift's values and Jacobian (against the torch
formulas and finite differences), the prediction and Q g (against the numpy path and the model's torch
predict), the error bound (against the batched numpy path, for every shipped symmetry), the filter's rows
(against the numpy assembly), and the whole filter step with the kernels on and off. Plus: KCBF_JIT=0 turns
them off in a fresh process, and a symmetry the kernel cannot express takes the numpy path.
"""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from kcbf import _jit, load_controller
from kcbf.bounds import kernels as bound_kernels
from kcbf.dictionaries.polytrig import PolyTrigDictionary, _stack_kernel, dubins_dictionary
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter
from kcbf.systems.symmetry import (
    PartialTranslationSymmetry,
    SE2Symmetry,
    Symmetry,
    TranslationSymmetry,
)

pytestmark = pytest.mark.skipif(not _jit.enabled(), reason="numba is not installed or KCBF_JIT=0")


@contextmanager
def numpy_paths():
    """The kernels off inside the block (the numpy paths answer), on again after."""
    _jit.ENABLED = False
    try:
        yield
    finally:
        _jit.ENABLED = True


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


def _dubins_states(rng, B):
    return np.c_[rng.uniform(-0.6, 0.6, B), rng.uniform(-0.3, 0.3, B), rng.uniform(-0.05, 0.16, B),
                 rng.uniform(-3.0, 3.0, B)]


def test_kernel_answers_were_compiled():
    assert hasattr(_stack_kernel, "signatures") and hasattr(bound_kernels.bound_one, "signatures")


@pytest.mark.parametrize("B", [1, 7, 64])
def test_polytrig_kernel_matches_torch_and_numpy(B):
    rng = np.random.default_rng(B)
    d = PolyTrigDictionary(rng.integers(0, 4, (30, 3)).tolist() + np.eye(3, dtype=int).tolist(),
                           [rng.choice(["none", "cos", "sin"]) for _ in range(30)] + ["none"] * 3,
                           rng.integers(0, 3, 33).tolist())
    x = rng.uniform(-1.5, 1.5, (B, 3))
    out = d._plan().stack_compiled(x)  # (D, 1 + n, B)
    xt = torch.from_numpy(x)
    np.testing.assert_allclose(out[:, 0].T, d(xt).numpy(), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(out[:, 1:].transpose(2, 0, 1), d.jacobian(xt).numpy(), rtol=1e-13, atol=1e-13)
    with numpy_paths():
        ref = d.stack_np(x)
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-14)
    h = 1e-6  # central differences of the values give the Jacobian columns
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (d._plan().stack_compiled(x + e)[:, 0] - d._plan().stack_compiled(x - e)[:, 0]) / (2 * h)
        np.testing.assert_allclose(out[:, 1 + j], fd, rtol=1e-6, atol=1e-7)


def test_polytrig_kernel_fails_when_a_derivative_is_wrong():
    """The comparison above can fail: one exponent off by one in the kernel's input changes the answer."""
    d = dubins_dictionary()
    plan = d._plan()
    x = np.array([[0.1, -0.2, 0.12, 0.7]])
    E, kind, tc, emax = plan.E, plan.kind, plan.tcoord, plan.emax
    bad = E.copy()
    bad[6, 2] += 1
    out_good, out_bad = np.empty((d.D, 5, 1)), np.empty((d.D, 5, 1))
    _stack_kernel(x, E, kind, tc, emax + 1, out_good)
    _stack_kernel(x, bad, kind, tc, emax + 1, out_bad)
    assert np.abs(out_good - out_bad).max() > 1e-4


def test_prediction_kernels_match_numpy_and_torch(ctrl):
    rng = np.random.default_rng(0)
    model = ctrl.model
    for x in _dubins_states(rng, 50):
        x = x[None]
        g = ctrl.system.g_np(x)
        xs, Q = model.predict_np(x)
        xs_d, Qg = model.predict_directions_np(x, g)
        with numpy_paths():
            xs0, Q0 = model.predict_np(x)
            xs0_d, Qg0 = model.predict_directions_np(x, g)
        scale = np.abs(model._CA_flat).sum(1).max()  # rounding of the sums scales with |C_x A^k|
        np.testing.assert_allclose(xs, xs0, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(Q, Q0, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(xs_d, xs0_d, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(Qg, Qg0, rtol=0, atol=1e-14 * scale)
        xt, Qt = model.predict(torch.from_numpy(x))
        np.testing.assert_allclose(xs, xt.numpy(), rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(Q, Qt.numpy(), rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("B", [2, 9, 63])
def test_a_few_states_take_the_compiled_product_and_match_the_gemm(ctrl, B, monkeypatch):
    """2 to 63 states: `predict_np` through `kernels.predict_many` (a spy counts its calls), C-contiguous,
    equal to the GEMM of the numpy path and to torch to rounding; an extreme state is not finite on both
    paths (which entries overflow depends on the lift's path); the public API returns the same arrays."""
    from kcbf.koopman import kernels

    rng = np.random.default_rng(B)
    model = ctrl.model
    x = _dubins_states(rng, B)
    x[-1, 2] = 1e155  # an extreme speed: its powers overflow
    calls = []
    many = kernels.predict_many
    monkeypatch.setattr(kernels, "predict_many", lambda *a: calls.append(1) or many(*a))
    xs, Q = model.predict_np(x)
    assert len(calls) == 1 and xs.flags.c_contiguous and Q.flags.c_contiguous
    with numpy_paths():
        xs0, Q0 = model.predict_np(x)
    assert len(calls) == 1

    def finite(a, b):  # per state: what the callers check (a non-finite prediction cannot certify)
        return np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2, 3))

    np.testing.assert_array_equal(finite(xs, Q), finite(xs0, Q0))
    assert not finite(xs, Q)[-1] and finite(xs, Q)[:-1].all()
    scale = np.abs(model._CA_flat).sum(1).max()
    np.testing.assert_allclose(xs[:-1], xs0[:-1], rtol=0, atol=1e-14 * scale)
    np.testing.assert_allclose(Q[:-1], Q0[:-1], rtol=0, atol=1e-14 * scale)
    xt, Qt = model.predict(torch.from_numpy(x[:-1]))
    np.testing.assert_allclose(xs[:-1], xt.numpy(), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(Q[:-1], Qt.numpy(), rtol=0, atol=1e-12 * scale)
    xa, Qa = ctrl.predict(torch.from_numpy(x[:-1]))
    assert xa.is_contiguous() and Qa.is_contiguous()
    torch.testing.assert_close(xa, torch.from_numpy(xs[:-1]), rtol=0, atol=0)
    # a heading two periods below the data in the batch: that state is shifted as the one-state path
    # shifts it, the others are untouched (`Controller._shifts` of a batch)
    far = x[:-1].copy()
    far[0, 3] -= 4 * np.pi
    xf, Qf = ctrl.predict(far)
    assert ctrl._shifts(far) is not None and ctrl._shifts(x[:-1]) is None
    x1, Q1 = ctrl.predict(far[:1])
    np.testing.assert_allclose(xf[0].numpy(), x1[0].numpy(), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(Qf[0].numpy(), Q1[0].numpy(), rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(xf[1:], xa[1:], rtol=0, atol=0)


def test_public_predict_one_state_takes_the_kernel_and_matches_torch(ctrl):
    x = torch.tensor([[0.1, -0.05, 0.09, 0.4]], dtype=torch.float64)
    xs, Q = ctrl.predict(x)
    assert xs.is_contiguous() and Q.is_contiguous() and xs.dtype == Q.dtype == torch.float64
    xt, Qt = ctrl._predict_torch(x)
    torch.testing.assert_close(xs, xt, rtol=0, atol=1e-12)
    torch.testing.assert_close(Q, Qt, rtol=0, atol=1e-12)
    lane = ctrl._express(x)  # the express lane, not the general checks
    assert lane is not None
    torch.testing.assert_close(lane[0], xs, rtol=0, atol=0)
    strided = torch.zeros(3, 8, dtype=torch.float64)[1:2, ::2]  # a (1, 4) view that is not contiguous
    strided.copy_(x)
    assert not strided.is_contiguous() and ctrl._express(strided) is not None
    for same in (strided, x.numpy().copy(), np.asfortranarray(x.numpy())):
        xs2, Q2 = ctrl.predict(same)
        torch.testing.assert_close(xs2, xs, rtol=0, atol=0)
        torch.testing.assert_close(Q2, Q, rtol=0, atol=0)
    x_before = x.clone()
    ctrl.predict(x)
    assert torch.equal(x, x_before)  # read through a view, never written
    nan = torch.tensor([[float("nan"), 0, 0, 0]], dtype=torch.float64)
    nan_heading = torch.tensor([[0, 0, 0, float("nan")]], dtype=torch.float64)
    for bad in (x.float(), x.clone().requires_grad_(True), nan, nan_heading, torch._neg_view(x),
                np.zeros((2, 4)), [[0.0, 0.0, 0.0, 0.0]]):
        assert ctrl._express(bad) is None
    for bad in (nan, nan_heading):
        with pytest.raises(ValueError, match="NaN or inf"):
            ctrl.predict(bad)
    torch.testing.assert_close(ctrl.predict(torch._neg_view(-x))[0], xs, rtol=0, atol=0)
    torch.testing.assert_close(ctrl.error_bound(torch._neg_view(-x)), ctrl.error_bound(x), rtol=0, atol=0)
    sparse = x.to_sparse()
    assert ctrl._express(sparse) is None
    with pytest.raises(ValueError, match="x: expected a dense tensor"):
        ctrl.predict(sparse)


def test_one_state_lift_and_the_express_lane_follow_the_model(ctrl):
    """`stack_one_np` is `stack_np`'s one state to the bit (any strides); the express lane's cached plan is
    rebuilt when the model, its dictionary's buffers or the kernels' switch change, so it never answers for
    a model the controller no longer has."""
    import copy

    rng = np.random.default_rng(3)
    d = ctrl.model.dictionary
    for x in _dubins_states(rng, 20):
        wide = np.zeros((1, 8))
        wide[0, ::2] = x
        for one in (x[None], wide[:, ::2]):
            np.testing.assert_array_equal(d.stack_one_np(one), d.stack_np(np.ascontiguousarray(one))[:, :, 0])
    c = copy.deepcopy(ctrl)
    x = torch.tensor([[0.2, 0.1, 0.3, -0.5]], dtype=torch.float64)
    xs0 = c.predict(x)[0].clone()
    assert c._express(x) is not None
    # new weights for the same dictionary object: the lane must read the new plan
    sd = c.model.dictionary.state_dict()
    E = sd["E"].clone()
    hi = int(torch.argmax(E.sum(1)))  # a feature of degree >= 2 (not a state coordinate itself)
    assert E[hi].sum() >= 2
    E[hi, int(torch.argmax(E[hi]))] += 1
    sd["E"] = E
    # and the exponents of its derivatives, which the torch path reads
    sd["dE"] = torch.clamp(E[:, None, :] - torch.eye(E.shape[1], dtype=E.dtype)[None], min=0.0)
    c.model.dictionary.load_state_dict(sd)
    c.model = type(c.model)(c.model.dictionary, c.model.A, c.model.K)
    xs1, Q1 = c.predict(x)
    xt, Qt = c._predict_torch(x)
    torch.testing.assert_close(xs1, xt, rtol=0, atol=1e-12)
    torch.testing.assert_close(Q1, Qt, rtol=0, atol=1e-12)
    assert c._express(x) is not None and not torch.equal(xs1, xs0)
    # another model object altogether (here: the original one): the lane serves it, not the last
    c.model = ctrl.model
    torch.testing.assert_close(c.predict(x)[0], xs0, rtol=0, atol=0)
    with numpy_paths():  # the kernels switched off: no express lane, the numpy path answers the same
        assert c._express(x) is None
        torch.testing.assert_close(c.predict(x)[0], xs0, rtol=0, atol=1e-12)
    assert c._express(x) is not None


def _bound_both_paths(bound, x, xs):
    """The bound at one state through the kernel, and through the batched numpy path (two copies)."""
    region = np.ones(1, dtype=bool)
    e, info = bound.evaluate_np(x, xs, region)
    e2, info2 = bound.evaluate_np(np.concatenate([x, x]), np.concatenate([xs, xs]), np.ones(2, dtype=bool))
    return e, info, e2[:1], {k: v[:1] for k, v in info2.items()}


def test_bound_kernel_matches_numpy_on_the_dubins_checkpoint(ctrl):
    rng = np.random.default_rng(1)
    b = ctrl.bound
    for x in _dubins_states(rng, 200):
        x = x[None]
        xs = ctrl.model.predict_np(x)[0]
        e, info, e2, info2 = _bound_both_paths(b, x, xs)
        np.testing.assert_allclose(e, e2, rtol=1e-13, atol=1e-16)
        assert info["nearest"][0] == info2["nearest"][0]
        np.testing.assert_allclose(info["mu"], info2["mu"], rtol=1e-13, atol=1e-16)


@pytest.mark.parametrize("make", [
    lambda: Symmetry(3, (0, 1), {2: 2 * np.pi}),
    lambda: TranslationSymmetry(3, (0, 1), {2: 2 * np.pi}),
    lambda: PartialTranslationSymmetry(3, (0, 1), (0,), {2: 2 * np.pi}),
    lambda: SE2Symmetry(4, (0, 1), 3, {}),
])
def test_bound_kernel_matches_numpy_for_every_symmetry(make):
    from kcbf.bounds.error_bound import ErrorBound

    sym = make()
    rng = np.random.default_rng(2)
    n, K, N = sym.n, 6, 300
    traj = rng.normal(size=(N, K + 1, n)).cumsum(axis=1) * 0.1
    c = len(sym.distance_coords)
    bound = ErrorBound((0, 1), sym, traj[:, 0], sym.relative(traj), np.abs(rng.normal(size=(K + 1, c))),
                       np.abs(rng.normal(size=K + 1)) * 1e-3, True, lambda x: torch.ones(len(x), dtype=bool),
                       n_candidates=5)
    for i in range(60):
        x = traj[i % N, :1] + rng.normal(size=(1, n)) * 0.05
        xs = traj[i % N][None] + rng.normal(size=(1, K + 1, n)) * 0.01
        e, info, e2, info2 = _bound_both_paths(bound, x, xs)
        np.testing.assert_allclose(e, e2, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(info["mu"], info2["mu"], rtol=1e-12, atol=1e-15)
    e_before = bound.evaluate_np(x, xs, np.ones(1, dtype=bool))[0]
    bound.gains = bound.gains * 2.0  # assigned anew: the kernel must see the new gains
    e_after = bound.evaluate_np(x, xs, np.ones(1, dtype=bool))[0]
    assert (e_after[1:] > e_before[1:]).all()


def test_a_symmetry_the_kernel_cannot_express_takes_the_numpy_path():
    class Mirrored(TranslationSymmetry):
        def apply(self, x, rel):
            return -super().apply(x, rel)

    assert Mirrored(3, (0, 1)).kernel_spec() is None
    assert TranslationSymmetry(3, (0, 1)).kernel_spec() is not None


@pytest.mark.parametrize("obstacles", [[CircleObstacle(0.5, 0.0, 0.05)],
                                       [CircleObstacle(0.5, 0.0, 0.05), CircleObstacle(0.2, 0.12, 0.03)], []])
def test_filter_step_with_and_without_kernels(ctrl, obstacles):
    f = RobustCBFFilter(ctrl, obstacles, alpha=2.0)
    rng = np.random.default_rng(3)
    X = _dubins_states(rng, 300)
    X[:100, :2] = [0.5, 0.0] + rng.uniform(-0.12, 0.12, (100, 2))
    U = rng.uniform(-1, 1, (300, 2)) * [0.5, 3.0]
    for x, u0 in zip(X, U, strict=True):
        u, info = f(x, u0)
        G, b = f._G.copy(), f._b.copy()
        with numpy_paths():
            u0_, info0 = f(x, u0)
        assert info.fallback == info0.fallback and info.reason == info0.reason and info.status == info0.status
        np.testing.assert_allclose(u, u0_, rtol=0, atol=1e-10)
        if not info.fallback:
            np.testing.assert_allclose(f._G, G, rtol=0, atol=1e-10)
            np.testing.assert_allclose(f._b, b, rtol=0, atol=1e-10)


def test_step_one_matches_step_quantities(ctrl):
    """`Controller.step_one` (the filter's compiled one-state path) against the batched numpy path: inside
    the region, with the heading beyond the data (a periodic shift), outside the region (|v| > v_max: +inf),
    and None for a prediction that is not finite."""
    rng = np.random.default_rng(5)
    X = _dubins_states(rng, 200)
    X[:40, 3] += rng.choice([-2, 2], 40) * 2 * np.pi  # headings a period or two away: shifted
    X[40:60, 2] = rng.uniform(0.16, 0.3, 20) * rng.choice([-1, 1], 20)  # outside |v| <= v_max
    shifted = outside = 0
    for x in X:
        g = ctrl.system.g_np(x[None])
        one = ctrl.step_one(x, g[0])
        with numpy_paths():
            xs, Qg, e, info = ctrl.step_quantities(x[None], g)
        assert one is not None
        xs1, Qg1, e1, mu1, in_region, finite = one
        scale = np.abs(ctrl.model._CA_flat).sum(1).max()
        np.testing.assert_allclose(xs1, xs[0], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(Qg1, Qg[0], rtol=0, atol=1e-13 * scale)
        assert in_region == bool(info["in_region"][0]) and finite
        np.testing.assert_allclose(e1, e[0], rtol=1e-12, atol=1e-15)
        assert mu1 == pytest.approx(float(info["mu"][0]), rel=1e-12, abs=1e-15)
        shifted += ctrl._shifts(x[None]) is not None
        outside += not in_region
    assert shifted >= 30 and outside >= 20
    x = np.array([0.1, 0.0, 0.1, 0.3])
    g = ctrl.system.g_np(x[None])[0]
    g[2, 0] = np.inf  # Q g not finite inside the region: the general path must answer
    assert ctrl.step_one(x, g) is None
    assert ctrl.model.predict_directions_one(x[None], g)[2] is False


def test_kcbf_jit_0_turns_the_kernels_off():
    code = ("import kcbf._jit as j, numpy as np\n"
            "from kcbf.dictionaries.polytrig import dubins_dictionary\n"
            "d = dubins_dictionary(); d.stack_np(np.zeros((1, 4)))\n"
            "print(j.enabled())\n")
    env = {**os.environ, "KCBF_JIT": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[0] == "False"


def test_qp_and_certificate_kernels_match_numpy():
    from kcbf.safety import kernels
    from kcbf.safety.certify import rows_met
    from kcbf.safety.qp import CBFQP

    rng = np.random.default_rng(4)
    qp = CBFQP(2, 12, np.array([-0.5, -3.0]), np.array([0.5, 3.0]))
    solved_both = 0
    for trial in range(400):
        G = rng.normal(size=(12, 2))
        b = rng.normal(size=12) * (0.05 if trial % 2 else 2.0)
        u0 = rng.uniform(-1, 1, 2) * [0.5, 3.0]
        if trial % 3 == 1:  # outside the box: the compiled box test, then the solver
            u0 *= 3.0
        if trial % 40 == 7:  # far outside: moved back along its direction first (`bounded_nominal`)
            u0 *= 1e6
        if trial % 50 == 0:
            G[3, 1] = np.nan
        r = qp.solve(G, b, u0)
        path = qp.last_path
        with numpy_paths():
            r0 = qp.solve(G, b, u0)
        assert (r.ok, r.status) == (r0.ok, r0.status)
        if r.ok:
            assert path == qp.last_path
        if r.ok:
            solved_both += 1
            np.testing.assert_allclose(r.u, r0.u, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(r.active, r0.active)
        u = rng.uniform(-1, 1, 2)
        for tol in (0.0, 1e-6, 1e-3):
            with numpy_paths():
                want = rows_met(G, b, u, tol)
            assert kernels.rows_met(G, b, u, tol) == want
    assert solved_both > 100
    G, b, u = np.array([[1.0, 0.0]]), np.array([1.0]), np.array([1.0 - 1e-7, 0.0])  # missed by 1e-7
    assert kernels.rows_met(G, b, u, 1e-6) and not kernels.rows_met(G, b, u, 1e-8)


def test_one_state_kernel_for_a_dictionary_without_a_stack():
    """A dictionary with only `features_and_jacobian_np` (the quadrotor's) goes through the same compiled
    product: equal to the numpy path and to torch's predict, in float64."""
    from _helpers import quad_starts

    from kcbf.dictionaries.quadrotor import QuadrotorDictionary
    from kcbf.koopman.model import KoopmanModel

    d = QuadrotorDictionary(51)
    rng = np.random.default_rng(5)
    A = np.eye(d.D) + 0.01 * rng.normal(size=(d.D, d.D))
    model = KoopmanModel(d, torch.from_numpy(A), K=12)
    for x in quad_starts(rng, 20):
        x = x[None]
        xs, Q = model.predict_np(x)
        with numpy_paths():
            xs0, Q0 = model.predict_np(x)
        xt, Qt = model.predict(torch.from_numpy(x))
        for got, want in ((xs, xs0), (Q, Q0), (xs, xt.numpy()), (Q, Qt.numpy())):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
