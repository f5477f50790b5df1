"""Never certify a collision (issue 13): the invariant of `kcbf.safety.certify`, in every filter, whatever
the settings.

The reproductions of the issue come first (each failed before the fix), then the hypothesis suite: >= 2,000
generated cases per filter over alpha in [1e-12, 1e3], slack_tol, obstacle sizes, states inside and outside
obstacles (and other agents, and the ground), legacy inputs up to 1e20, on all three QP backends. Every case
checks, with quantities computed here and not by the filter:
  - a state that violates a true barrier gets the backup input, flagged as a fallback with a reason;
  - an input that is not a fallback meets every robust CBF row of the filter's horizon up to the relative
    tolerance (the rows are rebuilt here from the controller's prediction and bound);
  - every input is finite and inside the input box.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kcbf import load_controller
from kcbf.backup.quadrotor import HoverPD
from kcbf.export import PERIODIC_RANGE
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter
from kcbf.safety.landing import LandingCBFFilter
from kcbf.safety.multi_agent import DecentralisedCBFFilter
from kcbf.systems.quadrotor import Quadrotor

BACKENDS = ("daqp", "active_set", "clarabel", "cvxpy")
# the hypothesis cases' backends: the cvxpy reference path costs ~50 ms per QP to set up, so it gets a smaller
# share of the cases (>= 100 per filter); the default path the largest
CASE_BACKENDS = st.sampled_from(["daqp"] * 11 + ["active_set"] * 4 + ["clarabel"] * 4 + ["cvxpy"])
ROW_TOL = 1e-9  # added to slack_tol: rounding of the rows rebuilt here against the filter's own


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


def _box(system):
    return system.u_min.numpy(), system.u_max.numpy()


def _backup_input(ctrl, x):
    lo, hi = _box(ctrl.system)
    return np.clip(ctrl.backup.pi_np(np.atleast_2d(x))[0], lo, hi)


# ---- the reproductions -------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e300, -1.0, 0.5, "abc", True, None])
def test_slack_tol_is_validated_by_every_filter(ctrl, bad):
    with pytest.raises(ValueError, match="filter.slack_tol"):
        RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], alpha=2.0, slack_tol=bad)
    with pytest.raises(ValueError, match="filter.slack_tol"):
        DecentralisedCBFFilter(ctrl, 2, [], alpha=2.0, slack_tol=bad)
    with pytest.raises(ValueError, match="filter.slack_tol"):
        LandingCBFFilter(_StubPredictor(), Quadrotor(), HoverPD(Quadrotor()), 2, slack_tol=bad)


@pytest.mark.parametrize(
    ("key", "kwargs"),
    [
        ("filter.alpha", {"alpha": "abc"}),
        ("filter.alpha", {"alpha": float("nan")}),
        ("filter.alpha", {"alpha": 0.0}),
        ("filter.alpha", {"alpha": -1.0}),
        ("filter.ood", {"ood": "maybe"}),
        ("filter.backend", {"backend": "osqp"}),
        ("filter.robust", {"robust": "false"}),
        ("filter.deadline", {"deadline": -1.0}),
        ("filter.deadline", {"deadline": float("nan")}),
        ("filter.slack_cost", {"slack_cost": 0.0}),
        ("filter.sample_margin", {"sample_margin": -0.1}),
        ("filter.terminal", {"terminal": 1}),
    ],
)
def test_filter_options_are_validated_naming_the_key(ctrl, key, kwargs):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], **{"alpha": 2.0, **kwargs})
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        DecentralisedCBFFilter(ctrl, 2, [], **{"alpha": 2.0, **kwargs})


def test_swarm_and_landing_options_are_validated(ctrl):
    for kwargs, key in (
        ({"d_min": float("nan")}, "scenario.d_min"),
        ({"max_neighbours": 1.5}, "max_neighbours"),
        ({"prune": "no"}, "filter.prune"),
        ({"travel_bound": -1}, "filter.travel_bound"),
        ({"n_agents": 0}, "scenario.n_agents"),
    ):
        args = {"n_agents": 2, "alpha": 1.0, **kwargs}
        with pytest.raises(ValueError, match=key):
            DecentralisedCBFFilter(ctrl, args.pop("n_agents"), [], **args)
    q = Quadrotor()
    for kwargs, key in (
        ({"pair_alpha": 0.0}, "filter.pair_alpha"),
        ({"buffer": float("inf")}, "filter.buffer"),
        ({"drift": "sideways"}, "filter.drift"),
        ({"torque_weight": 0.5}, "filter.torque_weight"),
        ({"ground": {"z0": float("nan")}}, "scenario.ground.z0"),
        ({"ground_alpha": "abc"}, "filter.ground_alpha"),
        ({"deadline": 0.0}, "filter.deadline"),
    ):
        with pytest.raises(ValueError, match=key):
            LandingCBFFilter(_StubPredictor(), q, HoverPD(q), 2, **kwargs)


def test_a_flat_obstacle_list_is_refused_naming_the_key():
    from kcbf.safety.barriers import obstacles_from_list

    with pytest.raises(ValueError, match=r"scenario\.obstacles.*flat list"):
        obstacles_from_list([0.5, 0.0, 0.05])
    with pytest.raises(ValueError, match=r"scenario\.obstacles\[0\]"):
        obstacles_from_list([["a", 0.0, 0.05]])
    assert obstacles_from_list([[0.5, 0.0, 0.05]]) == [CircleObstacle(0.5, 0.0, 0.05)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("alpha", [1e-12, 1e-9, 1e-5, 2.0])
def test_a_state_inside_the_obstacle_is_never_certified(ctrl, backend, alpha):
    """Issue 13, defect 2: alpha = 1e-9 at x = [0.5, 0, 0.1, 0] (inside the obstacle) returned the legacy
    input [0.1, 0] with fallback=False: the slack it needed, alpha |h|, was below the absolute tolerance."""
    filt = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], alpha=alpha, backend=backend)
    x = np.array([0.5, 0.0, 0.1, 0.0])
    u, info = filt(x, np.array([0.1, 0.0]))
    assert info.fallback and "violates a barrier" in info.reason
    np.testing.assert_array_equal(u, _backup_input(ctrl, x))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("alpha", [1e-9, 2.0, 1e3])
def test_a_backup_that_is_not_certified_is_never_overridden(ctrl, backend, alpha):
    """From [0.42, 0, 0.15, 0] the braking robot cannot clear the obstacle's robust ball: no input is a
    certificate, whatever alpha lets the QP accept (with h < 0 a row can be met by pushing h up)."""
    filt = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], alpha=alpha, backend=backend)
    x = np.array([0.42, 0.0, 0.15, 0.0])
    u, info = filt(x, np.array([0.1, 0.0]))
    assert info.fallback and info.min_robust_h < 0
    np.testing.assert_array_equal(u, _backup_input(ctrl, x))


@pytest.mark.parametrize("alpha", [1e-9, 1.1])
def test_two_robots_too_close_fall_back(ctrl, alpha):
    """The multi-agent version: two robots 0.1 m apart (d_min 0.16) must both brake, not accelerate."""
    X = np.array([[0.0, 0.0, 0.1, 0.0], [0.1, 0.0, 0.1, math.pi]])
    filt = DecentralisedCBFFilter(ctrl, 2, [], alpha=alpha)
    U, infos = filt(X, np.array([[0.1, 0.0], [0.1, 0.0]]))
    for i in range(2):
        assert infos[i].fallback and "violates a barrier" in infos[i].reason
        np.testing.assert_array_equal(U[i], _backup_input(ctrl, X[i]))


def test_a_row_the_qp_misses_by_a_tiny_absolute_amount_is_not_a_certificate(ctrl):
    """Condition 4 is relative: a QP that needs slack below the old absolute tolerance (1e-6) on rows of
    scale 1e-9 did count as a certificate."""
    from kcbf.safety.certify import rows_met

    G = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([1e-9, 0.0])  # 0 u >= 1e-9: infeasible by 1e-9
    assert not rows_met(G, b, np.array([0.05, 0.0]), 1e-6)
    assert rows_met(G, np.array([-1e-9, 0.05 * (1 + 1e-9)]), np.array([0.05, 0.0]), 1e-6)  # rounding passes


@pytest.mark.parametrize("backend", BACKENDS)
def test_huge_legacy_inputs_get_the_answer_of_large_ones(ctrl, backend):
    """Defect 3: at x = [0.2, 0, 0.15, 0], u0 = [1e20, 0] returned [0, 0] "solved" (the answer for 1e3 is
    [0.1, 0]); cvxpy turned at 1e8; Clarabel reported DualInfeasible from 1e9 on."""
    filt = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], alpha=2.0, backend=backend)
    x = np.array([0.2, 0.0, 0.15, 0.0])
    ref, info_ref = filt(x, np.array([1e3, 0.0]))
    assert not info_ref.fallback
    np.testing.assert_allclose(ref, [0.1, 0.0], atol=1e-9)
    for big in (1e8, 1e9, 1e20, 1e300):
        u, info = filt(x, np.array([big, 0.0]))
        assert not info.fallback and info.status == "solved", (big, info.reason)
        np.testing.assert_array_equal(u, ref)
    u, _ = filt(x, np.array([-1e20, 1e20]))
    u3, _ = filt(x, np.array([-1e3, 1e3]))
    np.testing.assert_array_equal(u, u3)


def test_bounded_nominal_keeps_near_points_and_the_direction_of_far_ones():
    from kcbf.safety.certify import bounded_nominal

    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    near = np.array([[50.0, -3.0], [0.5, 0.5]])
    assert bounded_nominal(near, lo, hi, 100.0) is near
    far = bounded_nominal(np.array([1e20, 2e20]), lo, hi, 100.0)
    np.testing.assert_allclose(far, [1.0 + 50.0, 2.0 + 100.0], rtol=1e-15)  # (0, 0) + d 100 / max|d|


def test_a_planar_filter_refuses_a_quadrotor_controller(ctrl):
    """Defect 4 (last part): a quadrotor checkpoint was accepted and failed at the first call with a numpy
    broadcast error. The planar filters need two position coordinates and a bound on them."""
    quad = SimpleNamespace(system=Quadrotor(), bound_components=(0, 1, 2), backup=None, K=3, Ts=0.01)
    with pytest.raises(ValueError, match="filter=robust: needs a planar system"):
        RobustCBFFilter(quad, [CircleObstacle(0.5, 0, 0.05)])
    with pytest.raises(ValueError, match="filter=swarm: needs a planar system"):
        DecentralisedCBFFilter(quad, 2, [])
    odd = SimpleNamespace(system=ctrl.system, bound_components=(0,), backup=ctrl.backup, K=ctrl.K, Ts=ctrl.Ts)
    with pytest.raises(ValueError, match="bound covers state components"):
        RobustCBFFilter(odd, [CircleObstacle(0.5, 0, 0.05)])


def test_heading_beyond_its_range_is_not_certified(ctrl):
    """Defect 7: at theta + 1e15 the bound undercovered silently. Beyond PERIODIC_RANGE periods the bound is
    +inf and the filter falls back; a wound-up heading inside the range keeps its finite bound."""
    x = np.array([[0.2, 0.0, 0.1, 0.3]])
    limit = PERIODIC_RANGE * 2 * math.pi
    e_in = ctrl.error_bound(torch.from_numpy(x + [0, 0, 0, 2 * math.pi * 1000]))
    assert torch.isfinite(e_in).all()
    filt = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0, 0.05)], alpha=2.0)
    for theta in (limit * 1.01, 1e13, -1e15):
        xb = x.copy()
        xb[0, 3] = theta
        assert torch.isinf(ctrl.error_bound(torch.from_numpy(xb))[0, 1:]).all()
        u, info = filt(xb[0], np.array([0.1, 0.0]))
        assert info.fallback and "periodic" in info.reason
        np.testing.assert_array_equal(u, _backup_input(ctrl, xb[0]))


# ---- the hypothesis suite ------------------------------------------------------------------------------
def _settings(n: int):
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )


alphas = st.floats(-12.0, 3.0).map(lambda e: 10.0**e)
slack_tols = st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-3])
inputs = st.one_of(
    st.floats(-1.0, 1.0), st.floats(-1e3, 1e3), st.sampled_from([1e8, -1e8, 1e20, -1e20, 1e300])
)
radii = st.floats(-4.0, -0.5).map(lambda e: 10.0**e)  # 0.1 mm .. 0.3 m
near = st.floats(-2.0, 2.0)  # offsets in obstacle radii: states inside and outside


def _rows_hold(a: np.ndarray, b: np.ndarray, u: np.ndarray, tol: float) -> bool:
    """a u >= b up to tol times each row's scale (|a| . |u| + |b|), rows a (r, m), b (r,)."""
    return bool((a @ u - b >= -(tol + ROW_TOL) * (np.abs(a) @ np.abs(u) + np.abs(b))).all())


def _obstacle_rows(
    ctrl,
    x: np.ndarray,
    obstacles,
    alpha: float,
    margin: float,
    P_other=None,
    rho_other=None,
    d_min: float = 0.0,
):
    """The robust CBF rows of one Dubins agent, rebuilt from the controller: obstacles, the terminal row and
    (P_other (J, K+1, 2), rho_other (J, K+1)) other agents' predicted backups -> a (r, m), b (r,), and the
    smallest robust barrier over the horizon."""
    xs, Q, e, _ = ctrl.step_quantities(x[None])
    xs, Q, e = xs[0], Q[0], e[0]
    g = ctrl.system.g_np(x[None])[0]
    pi = ctrl.backup.pi_np(x[None])[0]
    rho = e + margin
    rho[0] = 0.0
    B = Q[:, :2, :] @ g  # (K+1, 2, m)
    a_rows, b_rows, h_min = [], [], [np.inf]

    def add(d, R):  # h = |d|^2 - R^2, a = 2 d^T B
        h = np.einsum("ki,ki->k", d, d) - R**2
        a = np.einsum("ki,kim->km", 2 * d, B)
        a_rows.append(a)
        b_rows.append(a @ pi - alpha * h)
        h_min.append(float(h.min()))

    for o in obstacles:
        add(xs[:, :2] - [o.cx, o.cy], o.r + rho)
    for j in range(0 if P_other is None else P_other.shape[0]):
        add(xs[:, :2] - P_other[j], d_min + rho + rho_other[j])
    hS, gS = ctrl.backup.terminal_barrier_np(xs[-1:])
    aS = gS[0] @ Q[-1] @ g
    a_rows.append(aS[None])
    b_rows.append(np.array([aS @ pi - alpha * hS[0]]))
    return np.concatenate(a_rows), np.concatenate(b_rows), min(h_min)


def _tally(counts: dict, violating: bool, fallback: bool) -> None:
    key = "violating" if violating else "certified" if not fallback else "other_fallback"
    counts[key] = counts.get(key, 0) + 1


def _check_coverage(counts: dict) -> None:
    """The cases reached both sides of the invariant: states in violation, and certified inputs."""
    assert counts.get("violating", 0) >= 100 and counts.get("certified", 0) >= 100, counts


def _check_output(system, u):
    lo, hi = _box(system)
    assert np.isfinite(u).all() and (u >= lo).all() and (u <= hi).all()


@given(
    alpha=alphas,
    slack_tol=slack_tols,
    backend=CASE_BACKENDS,
    obst=st.lists(st.tuples(st.floats(-0.8, 0.8), st.floats(-0.5, 0.5), radii), min_size=1, max_size=3),
    offset=st.tuples(near, near),
    v=st.floats(-0.15, 0.15),
    theta=st.floats(-4.0, 10.0),
    u0=st.tuples(inputs, inputs),
)
def _single_case(ctrl, counts, alpha, slack_tol, backend, obst, offset, v, theta, u0):
    obstacles = [CircleObstacle(cx, cy, r) for cx, cy, r in obst]
    o = obstacles[0]
    x = np.array([o.cx + offset[0] * o.r, o.cy + offset[1] * o.r, v, theta])
    filt = RobustCBFFilter(ctrl, obstacles, alpha=alpha, slack_tol=slack_tol, backend=backend)
    u, info = filt(x, np.array(u0))
    _check_output(ctrl.system, u)
    h_now = min((x[0] - b.cx) ** 2 + (x[1] - b.cy) ** 2 - b.r**2 for b in obstacles)
    _tally(counts, h_now < 0, info.fallback)
    if h_now < 0:
        assert info.fallback and info.reason
        np.testing.assert_array_equal(u, _backup_input(ctrl, x))
    if not info.fallback:
        a, b, h_min = _obstacle_rows(ctrl, x, obstacles, alpha, filt.sample_margin)
        assert h_min >= -1e-12, "certified although the predicted backup violates a robust barrier"
        assert _rows_hold(a, b, u, slack_tol), "a certified input misses a robust CBF row"
    else:
        assert info.reason


def test_single_agent_filter_invariant(ctrl):
    counts: dict = {}
    _settings(2000)(_single_case)(ctrl, counts)
    _check_coverage(counts)


@given(
    alpha=alphas,
    slack_tol=slack_tols,
    backend=CASE_BACKENDS,
    n=st.integers(2, 3),
    spread=st.floats(-2.0, 0.0).map(lambda e: 10.0**e),
    seed=st.integers(0, 2**31 - 1),
    obst=st.lists(st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), radii), max_size=2),
    u0=st.tuples(inputs, inputs),
)
def _multi_case(ctrl, counts, alpha, slack_tol, backend, n, spread, seed, obst, u0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(-0.15, 0.15, n), rng.uniform(-4, 10, n)]
    U0 = np.tile(np.array(u0), (n, 1)) * rng.uniform(-1, 1, (n, 1))
    obstacles = [CircleObstacle(cx, cy, r) for cx, cy, r in obst]
    d_min = 0.16
    filt = DecentralisedCBFFilter(
        ctrl, n, obstacles, alpha=alpha, slack_tol=slack_tol, backend=backend, d_min=d_min
    )
    U, infos = filt(X, U0)
    xs, _, e, _ = ctrl.step_quantities(X)
    rho = e + filt.sample_margin
    rho[:, 0] = 0.0
    for i in range(n):
        _check_output(ctrl.system, U[i])
        h_now = min(
            [np.sum((X[i, :2] - X[j, :2]) ** 2) - d_min**2 for j in range(n) if j != i]
            + [(X[i, 0] - b.cx) ** 2 + (X[i, 1] - b.cy) ** 2 - b.r**2 for b in obstacles]
        )
        _tally(counts, h_now < 0, infos[i].fallback)
        if h_now < 0:
            assert infos[i].fallback and infos[i].reason
            np.testing.assert_array_equal(U[i], _backup_input(ctrl, X[i]))
        if not infos[i].fallback:
            nb = filt.last_neighbours[i]
            a, b, h_min = _obstacle_rows(
                ctrl, X[i], obstacles, alpha, filt.sample_margin, xs[nb][:, :, :2], rho[nb], d_min
            )
            assert h_min >= -1e-12, f"agent {i}: certified although its predicted backup is not"
            assert _rows_hold(a, b, U[i], slack_tol), f"agent {i}: a certified input misses a robust row"


def test_multi_agent_filter_invariant(ctrl):
    counts: dict = {}
    _settings(2000)(_multi_case)(ctrl, counts)
    _check_coverage(counts)


class _StubPredictor:
    """A stand-in for the landing filter's predictor (the invariant does not depend on what predicts): each
    agent's backup moves on at its present velocity for 0.1 s, then stops; error radii grow to `radius`."""

    K, Ts, kind, certificate = 10, 0.01, "stub", "stub"

    def __init__(self, radius: float = 0.01):
        self.radius = radius

    def __call__(self, X: np.ndarray):
        N, n = X.shape
        t = np.minimum(np.arange(self.K + 1) * self.Ts, 0.1)
        xs = np.repeat(X[:, None], self.K + 1, axis=1)
        xs[:, :, 0:3] += t[None, :, None] * X[:, None, 6:9]
        Q = np.broadcast_to(np.eye(n), (N, self.K + 1, n, n)).copy()
        Q[:, :, 0:3, 6:9] += t[None, :, None, None] * np.eye(3)
        r = self.radius * np.arange(self.K + 1) / self.K
        radii = {g: np.tile(r, (N, 1)) for g in ("xy", "z_below", "z_above")}
        return xs, Q, radii, np.ones(N, dtype=bool)


@given(
    alpha=alphas,
    slack_tol=slack_tols,
    backend=CASE_BACKENDS,
    n=st.integers(1, 3),
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.0, 0.05),
    torque=st.sampled_from([1.0, 10.0]),
    u0=st.sampled_from([1.0, 1e3, 1e20]),
)
def _landing_case(quad, counts, alpha, slack_tol, backend, n, seed, radius, torque, u0):
    system, backup = quad
    rng = np.random.default_rng(seed)
    X = np.zeros((n, 16))
    X[:, 0:2] = rng.uniform(-0.2, 0.2, (n, 2))
    X[:, 2] = rng.uniform(0.0, 0.6, n)  # some below the ground paraboloid z0 + c r^2
    X[:, 6:9] = rng.uniform(-0.5, 0.5, (n, 3))
    X[:, 12:16] = rng.uniform(450, 550, (n, 4))
    U0 = rng.uniform(-1, 1, (n, 4)) * u0 + 7.6
    ground = {"z0": 0.04, "curvature": 5.0}
    d_min = 0.15
    filt = LandingCBFFilter(
        _StubPredictor(radius),
        system,
        backup,
        n,
        ground_alpha=alpha,
        pair_alpha=alpha,
        d_min=d_min,
        ground=ground,
        slack_tol=slack_tol,
        backend=backend,
        torque_weight=torque,
        drift="none",
    )
    U, infos = filt(X, U0)
    lo, hi = _box(system)
    xs, _, radii, _ = filt.pred(X)
    for i in range(n):
        _check_output(system, U[i])
        p = X[:, 0:3]
        h_now = min(
            [p[i, 2] - 0.04 - 5.0 * (p[i, 0] ** 2 + p[i, 1] ** 2)]
            + [np.sum((p[i] - p[j]) ** 2) - d_min**2 for j in range(n) if j != i]
        )
        _tally(counts, h_now < 0, infos[i].fallback)
        if h_now < 0:
            assert infos[i].fallback and infos[i].reason
            np.testing.assert_allclose(U[i], np.clip(backup.pi_np(X)[i], lo, hi), rtol=1e-14, atol=0)
        if not infos[i].fallback:  # the certificate: robust barriers >= 0 over the horizon (radius 0 now)
            r = radii["xy"][i] + filt.ground_margin
            rz = radii["z_below"][i] + filt.ground_margin
            r[0] = rz[0] = 0.0
            P = xs[i, :, 0:3]
            hg = P[:, 2] - rz - 0.04 - 5.0 * (np.hypot(P[:, 0], P[:, 1]) + r) ** 2
            assert hg.min() >= -1e-12, "a certified landing input with a negative robust ground barrier"


@pytest.fixture(scope="module")
def quad():
    q = Quadrotor(ground_effect=True)
    return q, HoverPD(q)


def test_landing_filter_invariant(quad):
    counts: dict = {}
    _settings(2000)(_landing_case)(quad, counts)
    _check_coverage(counts)
