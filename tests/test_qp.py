"""Tests for kcbf.safety.qp (CBF-QP safety filter core)."""

from __future__ import annotations

import types

import numpy as np
import pytest

from kcbf.safety.qp import CBFQP, QPResult, project_halfspace

BACKENDS = ["daqp", "active_set", "clarabel", "cvxpy"]
BIG = 1e6  # "huge" box half-width
ATOL = 1e-6
# With a positive slack the objective is dominated by slack_cost * s (~5e5 here), so the solver's
# relative duality-gap tolerance pins the slack tightly but u (the quadratic part) only to ~1e-6.
ATOL_INFEASIBLE_U = 1e-5


def _box(m: int, half: float) -> tuple[np.ndarray, np.ndarray]:
    return -half * np.ones(m), half * np.ones(m)


def _random_feasible(rng: np.random.Generator, m: int, n_c: int, half: float = 2.0):
    """Random G, b, u0 such that {G u >= b} intersects the box [-half, half]^m with margin."""
    G = rng.standard_normal((n_c, m))
    u_feas = rng.uniform(-0.5 * half, 0.5 * half, size=m)
    b = G @ u_feas - rng.uniform(0.05, 1.0, size=n_c)
    u0 = rng.uniform(-1.5 * half, 1.5 * half, size=m)
    return G, b, u0


# --------------------------------------------------------------------------- project_halfspace
def test_project_halfspace_closed_form():
    u = project_halfspace(np.array([3.0, 4.0]), 5.0, np.zeros(2))
    np.testing.assert_allclose(u, [0.6, 0.8], rtol=0, atol=1e-15)
    u0 = np.array([1.0, -2.0])
    np.testing.assert_array_equal(project_halfspace(np.array([3.0, 4.0]), -10.0, u0), u0)
    with pytest.raises(ValueError, match="g"):
        project_halfspace(np.zeros(2), 1.0, u0)
    with pytest.raises(ValueError, match="u0"):
        project_halfspace(np.ones(2), 1.0, np.ones(3))


# --------------------------------------------------------------------------- closed-form cases
@pytest.mark.parametrize("backend", BACKENDS)
def test_single_constraint_matches_halfspace_projection(backend):
    rng = np.random.default_rng(1)
    for m in (2, 3, 4):
        qp = CBFQP(m, 1, *_box(m, BIG), backend=backend)
        for _ in range(5):
            g = rng.standard_normal(m)
            u0 = rng.standard_normal(m)
            b = float(g @ u0) + rng.uniform(0.1, 2.0)  # violated by u0 -> projection binds
            res = qp.solve(g[None, :], np.array([b]), u0)
            assert res.ok and res.status == "solved"
            assert res.u.shape == (m,) and res.u.dtype == np.float64
            np.testing.assert_allclose(res.u, project_halfspace(g, b, u0), rtol=0, atol=ATOL)
            assert abs(res.slack) <= 1e-7
            assert res.active.shape == (1,) and res.active.dtype == bool and res.active[0]
            assert np.isfinite(res.solve_time) and res.solve_time > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_inactive_constraint_returns_u0(backend):
    m = 3
    qp = CBFQP(m, 1, *_box(m, BIG), backend=backend)
    g = np.array([1.0, -2.0, 0.5])
    u0 = np.array([0.4, -0.3, 1.2])
    b = float(g @ u0) - 1.0
    res = qp.solve(g[None, :], np.array([b]), u0)
    assert res.ok
    np.testing.assert_allclose(res.u, u0, rtol=0, atol=ATOL)
    np.testing.assert_allclose(res.u, project_halfspace(g, b, u0), rtol=0, atol=ATOL)
    assert not res.active[0]
    assert abs(res.slack) <= 1e-7


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_clipping_without_binding_constraint(backend):
    m = 4
    u_min = np.array([-1.0, -2.0, 0.0, -0.5])
    u_max = np.array([1.0, 2.0, 3.0, 0.5])
    qp = CBFQP(m, 2, u_min, u_max, backend=backend)
    G = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 1.0, 1.0]])
    b = np.array([-50.0, -50.0])  # never binding inside the box
    u0 = np.array([5.0, -7.0, 1.5, 0.2])
    res = qp.solve(G, b, u0)
    assert res.ok
    np.testing.assert_allclose(res.u, np.clip(u0, u_min, u_max), rtol=0, atol=ATOL)
    assert not res.active.any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_constraint_and_box_active_together(backend):
    # Separable: u1 >= 2 binds, u2 is clipped at its upper bound.
    qp = CBFQP(2, 1, np.array([-1.0, -1.0]), np.array([3.0, 3.0]), backend=backend)
    res = qp.solve(np.array([[1.0, 0.0]]), np.array([2.0]), np.array([0.0, 5.0]))
    assert res.ok
    np.testing.assert_allclose(res.u, [2.0, 3.0], rtol=0, atol=ATOL)
    assert res.active[0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_active_mask_multiple_rows(backend):
    qp = CBFQP(2, 4, *_box(2, BIG), backend=backend)
    G = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0], [1.0, 1.0]])
    b = np.array([1.0, -5.0, 2.0, -3.0])  # rows 0 and 2 are the same half-space u1 >= 1
    res = qp.solve(G, b, np.zeros(2))
    assert res.ok
    np.testing.assert_allclose(res.u, [1.0, 0.0], rtol=0, atol=ATOL)
    np.testing.assert_array_equal(res.active, [True, False, True, False])


# --------------------------------------------------------------------------- infeasibility -> slack
@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_rows_use_shared_slack(backend):
    # u1 >= 0.5 and u1 <= -0.5 contradict: the best shared slack is 0.5 at u1 = 0.
    qp = CBFQP(2, 2, *_box(2, 1.0), backend=backend)
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([0.5, 0.5])
    u0 = np.array([0.8, 0.3])
    res = qp.solve(G, b, u0)
    assert res.ok and res.status == "solved"
    assert res.slack > 0.1
    np.testing.assert_allclose(res.slack, 0.5, rtol=0, atol=ATOL)
    np.testing.assert_allclose(res.u, [0.0, 0.3], rtol=0, atol=ATOL_INFEASIBLE_U)
    assert np.all(G @ res.u + res.slack >= b - 1e-7)
    assert res.active.all()


@pytest.mark.parametrize("fault", ["misses_a_row", "not_finite", "raises", "flag"])
def test_daqp_answers_that_fail_their_check_go_to_clarabel(monkeypatch, fault):
    """DAQP's answer is checked before it is used (the compiled check when the kernels are on): a point that
    misses a row beyond 1e-9, a non-finite one, an exception or an exit flag other than 1 hands the problem
    to Clarabel, whose answer equals the reference (cvxpy) and meets every row."""
    rng = np.random.default_rng(11)
    G, b, u0 = _random_feasible(rng, 2, 12)
    while CBFQP(2, 12, *_box(2, 2.0), backend="daqp").solve(G, b, u0).status != "solved" or \
            np.all(G @ u0 >= b):  # a problem where the nominal input misses a row: a solver must answer
        G, b, u0 = _random_feasible(rng, 2, 12)
    qp = CBFQP(2, 12, *_box(2, 2.0), backend="daqp")
    want = CBFQP(2, 12, *_box(2, 2.0), backend="cvxpy").solve(G, b, u0)

    def broken(G_, b_, u0_):
        if fault == "raises":
            raise RuntimeError("daqp exploded")
        if fault == "flag":
            return np.zeros(2), -3
        bad = np.array([np.nan, 0.0]) if fault == "not_finite" else u0_.copy()  # u0 misses a row
        return bad, 1

    monkeypatch.setattr(qp, "daqp_raw", broken)
    res = qp.solve(G, b, u0)
    assert res.ok and qp.last_path == "clarabel"
    np.testing.assert_allclose(res.u, want.u, rtol=0, atol=1e-6)
    assert np.all(G @ res.u >= b - 1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_because_of_box(backend):
    # u1 >= 1.5, u2 >= 1.2 with |u| <= 1: u = (1, 1), s = 0.5; the looser row is not active.
    qp = CBFQP(2, 2, *_box(2, 1.0), backend=backend)
    G = np.eye(2)
    b = np.array([1.5, 1.2])
    res = qp.solve(G, b, np.zeros(2))
    assert res.ok
    assert res.slack > 0.1
    np.testing.assert_allclose(res.slack, 0.5, rtol=0, atol=ATOL)
    # u1 must sit at the box; u2 only needs u2 >= 0.7 so it moves no further than that.
    np.testing.assert_allclose(res.u, [1.0, 0.7], rtol=0, atol=ATOL_INFEASIBLE_U)
    assert np.all(G @ res.u + res.slack >= b - 1e-7)
    assert np.all(res.u <= 1.0 + 1e-7) and np.all(res.u >= -1.0 - 1e-7)
    # Row 0 binds with a multiplier ~slack_cost; row 1's residual is only known to ~ATOL_INFEASIBLE_U.
    assert res.active[0]


# --------------------------------------------------------------------------- backend agreement
@pytest.mark.parametrize("m", [2, 4])
@pytest.mark.parametrize("n_c", [17, 101])
def test_backends_agree_on_random_feasible_problems(m, n_c):
    rng = np.random.default_rng(1000 * m + n_c)
    lo, hi = _box(m, 2.0)
    qp_cl = CBFQP(m, n_c, lo, hi, backend="clarabel")
    qp_cv = CBFQP(m, n_c, lo, hi, backend="cvxpy")
    qp_as = CBFQP(m, n_c, lo, hi, backend="active_set")
    qp_dq = CBFQP(m, n_c, lo, hi, backend="daqp")
    for _ in range(50):
        G, b, u0 = _random_feasible(rng, m, n_c)
        r_cl = qp_cl.solve(G, b, u0)
        r_cv = qp_cv.solve(G, b, u0)
        r_as = qp_as.solve(G, b, u0)
        r_dq = qp_dq.solve(G, b, u0)
        assert r_cl.ok and r_cv.ok and r_as.ok and r_dq.ok, (r_cl.status, r_cv.status, r_as.status)
        assert qp_as.last_path in ("active_set", "nominal") and qp_dq.last_path in ("daqp", "nominal")
        np.testing.assert_allclose(r_cl.u, r_cv.u, rtol=0, atol=ATOL)
        np.testing.assert_allclose(r_as.u, r_cl.u, rtol=0, atol=ATOL)
        np.testing.assert_allclose(r_dq.u, r_as.u, rtol=0, atol=1e-12)  # the two exact paths: to rounding
        np.testing.assert_array_equal(r_as.active, r_cl.active)
        np.testing.assert_array_equal(r_dq.active, r_as.active)
        assert r_dq.slack == 0.0 and r_as.slack == 0.0
        # feasible problems: no slack, constraints and box hold
        assert abs(r_cl.slack) <= 1e-7 and abs(r_cv.slack) <= 1e-7
        assert np.all(G @ r_cl.u >= b - 1e-7)
        assert np.all(r_cl.u >= lo - 1e-7) and np.all(r_cl.u <= hi + 1e-7)


def test_cvxpy_problem_is_dpp():
    qp = CBFQP(3, 17, *_box(3, 1.0), backend="cvxpy")
    assert qp.problem is not None
    assert qp.problem.is_dpp()
    assert CBFQP(3, 17, *_box(3, 1.0), backend="clarabel").problem is None


# --------------------------------------------------------------------------- repeated solves (update path)
@pytest.mark.parametrize("backend", BACKENDS)
def test_repeated_solves_match_fresh_objects(backend):
    rng = np.random.default_rng(7)
    m, n_c = 3, 17
    lo, hi = _box(m, 1.5)
    reused = CBFQP(m, n_c, lo, hi, backend=backend)
    if backend == "clarabel":
        assert reused.data_updates  # the in-place update path is the one under test
    # The direct path pushes exactly the data a fresh solver is built from, so results agree to
    # round-off. cvxpy re-canonicalises per call; with a positive slack the objective is ~slack_cost*s
    # and the relative gap tolerance only pins u to ~1e-5 there.
    tol_feas, tol_infeas = (1e-10, 1e-10) if backend == "clarabel" else (1e-6, 1e-4)
    for k in range(20):
        G = rng.standard_normal((n_c, m))
        if k % 4 == 1:
            G[rng.random(G.shape) < 0.5] = 0.0  # exact zeros must not break the fixed pattern
        u_feas = rng.uniform(-0.75, 0.75, size=m)
        b = G @ u_feas - rng.uniform(0.05, 1.0, size=n_c)
        u0 = rng.uniform(-2.0, 2.0, size=m)
        infeasible = k % 4 == 3
        if infeasible:
            b = b + 3.0  # no u in the box satisfies every row -> positive slack
        r_re = reused.solve(G, b, u0)
        r_fr = CBFQP(m, n_c, lo, hi, backend=backend).solve(G, b, u0)
        assert r_re.ok and r_fr.ok
        tol = tol_infeas if infeasible else tol_feas
        np.testing.assert_allclose(r_re.u, r_fr.u, rtol=0, atol=tol)
        np.testing.assert_allclose(r_re.slack, r_fr.slack, rtol=0, atol=1e-8)
        if infeasible:
            assert r_re.slack > 1e-3
        else:
            assert abs(r_re.slack) <= 1e-7
            np.testing.assert_array_equal(r_re.active, r_fr.active)
        assert np.all(G @ r_re.u + r_re.slack >= b - 1e-7)


def test_clarabel_rebuild_fallback_matches_update_path(monkeypatch):
    rng = np.random.default_rng(11)
    m, n_c = 2, 17
    lo, hi = _box(m, 2.0)
    fast = CBFQP(m, n_c, lo, hi, backend="clarabel")
    slow = CBFQP(m, n_c, lo, hi, backend="clarabel")
    monkeypatch.setattr(slow, "data_updates", False)  # as if Clarabel refused data updates
    first_solver = slow.solver
    for _ in range(5):
        G, b, u0 = _random_feasible(rng, m, n_c)
        r_fast, r_slow = fast.solve(G, b, u0), slow.solve(G, b, u0)
        assert r_fast.ok and r_slow.ok
        np.testing.assert_allclose(r_fast.u, r_slow.u, rtol=0, atol=1e-10)
    assert slow.solver is not first_solver


def test_clarabel_handles_all_zero_G():
    qp = CBFQP(2, 3, *_box(2, 1.0), backend="clarabel")
    res = qp.solve(np.zeros((3, 2)), np.array([-1.0, 0.5, -2.0]), np.array([0.2, 3.0]))
    # 0 >= 0.5 - s  ->  s = 0.5; u is the clipped u0.
    assert res.ok
    np.testing.assert_allclose(res.u, [0.2, 1.0], rtol=0, atol=ATOL_INFEASIBLE_U)
    np.testing.assert_allclose(res.slack, 0.5, rtol=0, atol=ATOL)
    # and the same object then solves a problem with a non-zero G correctly
    res2 = qp.solve(np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]), np.array([0.7, -1.0, -1.0]), np.zeros(2))
    np.testing.assert_allclose(res2.u, [0.7, 0.0], rtol=0, atol=ATOL)
    assert abs(res2.slack) <= 1e-7


# --------------------------------------------------------------------------- bad data
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("which", ["G", "b", "u0"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_data_returns_not_ok(backend, which, bad):
    m, n_c = 2, 3
    qp = CBFQP(m, n_c, *_box(m, 1.0), backend=backend)
    data = {"G": np.ones((n_c, m)), "b": np.zeros(n_c), "u0": np.zeros(m)}
    data[which].flat[1] = bad
    res = qp.solve(data["G"], data["b"], data["u0"])
    assert isinstance(res, QPResult)
    assert not res.ok
    assert res.status == "nonfinite_data"
    assert res.u is None
    assert np.isnan(res.slack)
    assert res.active.shape == (n_c,) and not res.active.any()
    # the object is still usable afterwards
    ok = qp.solve(np.ones((n_c, m)), np.zeros(n_c), np.zeros(m))
    assert ok.ok


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("G_shape", "b_shape", "u0_shape", "name"),
    [
        ((3, 3), (3,), (2,), "G"),
        ((2, 3), (3,), (2,), "G"),
        ((3,), (3,), (2,), "G"),
        ((3, 2), (4,), (2,), "b"),
        ((3, 2), (3, 1), (2,), "b"),
        ((3, 2), (3,), (3,), "u0"),
        ((3, 2), (3,), (1, 2), "u0"),
    ],
)
def test_wrong_shapes_raise(backend, G_shape, b_shape, u0_shape, name):
    qp = CBFQP(2, 3, *_box(2, 1.0), backend=backend)
    with pytest.raises(ValueError, match=rf"\b{name} must have shape"):
        qp.solve(np.zeros(G_shape), np.zeros(b_shape), np.zeros(u0_shape))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"m": 0}, "m"),
        ({"m": 2.5}, "m"),
        ({"n_constraints": 0}, "n_constraints"),
        ({"u_min": np.zeros(3)}, "u_min"),
        ({"u_max": np.array([1.0, np.nan])}, "u_max"),
        ({"u_min": np.array([-np.inf, -1.0])}, "u_min"),
        ({"u_min": np.array([2.0, -1.0])}, "u_min"),  # u_min > u_max
        ({"slack_cost": 0.0}, "slack_cost"),
        ({"slack_cost": -1.0}, "slack_cost"),
        ({"slack_cost": np.nan}, "slack_cost"),
        ({"backend": "osqp"}, "backend"),
        ({"active_tol": -1.0}, "active_tol"),
        ({"max_iter": 0}, "max_iter"),
        ({"time_limit": 0.0}, "time_limit"),
    ],
)
def test_bad_constructor_args_raise(kwargs, name):
    args = {"m": 2, "n_constraints": 3, "u_min": -np.ones(2), "u_max": np.ones(2)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        CBFQP(**args)


# --------------------------------------------------------------------------- fault injection
class _SolverProxy:
    """Stands in for clarabel.DefaultSolver (whose methods are read-only) with a faulty solve."""

    def __init__(self, real, solve):
        self._real = real
        self._solve = solve

    def update(self, **kwargs):
        return self._real.update(**kwargs)

    def solve(self):
        return self._solve(self._real)


def _problem_data():
    return np.array([[1.0, 0.0]]), np.array([0.5]), np.zeros(2)


def test_clarabel_solver_exception_is_caught(monkeypatch):
    qp = CBFQP(2, 1, *_box(2, 1.0), backend="clarabel")

    def boom(real):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(qp, "solver", _SolverProxy(qp.solver, boom))
    res = qp.solve(*_problem_data())
    assert not res.ok
    assert res.status.startswith("solver_error")
    assert "injected failure" in res.status
    assert res.u is None and np.isnan(res.slack) and not res.active.any()


def test_clarabel_nan_solution_is_rejected(monkeypatch):
    qp = CBFQP(2, 1, *_box(2, 1.0), backend="clarabel")

    def nan_solution(real):
        sol = real.solve()  # a genuine Solved status ...
        return types.SimpleNamespace(status=sol.status, x=[np.nan, 0.1, 0.0])  # ... with NaN in x

    monkeypatch.setattr(qp, "solver", _SolverProxy(qp.solver, nan_solution))
    res = qp.solve(*_problem_data())
    assert not res.ok
    assert res.status == "nonfinite_solution"
    assert res.u is None


def test_clarabel_non_optimal_status_is_rejected(monkeypatch):
    import clarabel

    qp = CBFQP(2, 1, *_box(2, 1.0), backend="clarabel")
    fake = types.SimpleNamespace(status=clarabel.SolverStatus.NumericalError, x=[0.0, 0.0, 0.0])
    monkeypatch.setattr(qp, "solver", _SolverProxy(qp.solver, lambda real: fake))
    res = qp.solve(*_problem_data())
    assert not res.ok
    assert res.status == "not_solved: NumericalError"


@pytest.mark.parametrize("backend", ["clarabel", "cvxpy"])
def test_iteration_limit_gives_not_solved(backend):
    qp = CBFQP(2, 1, *_box(2, 1.0), backend=backend, max_iter=1)
    res = qp.solve(*_problem_data())
    assert not res.ok
    assert res.status.startswith(("not_solved", "solver_error"))
    assert res.u is None


def test_cvxpy_solver_exception_is_caught(monkeypatch):
    qp = CBFQP(2, 1, *_box(2, 1.0), backend="cvxpy")

    def boom(*args, **kwargs):
        raise RuntimeError("injected cvxpy failure")

    monkeypatch.setattr(qp.problem, "solve", boom)
    res = qp.solve(*_problem_data())
    assert not res.ok
    assert res.status.startswith("solver_error")
    assert res.u is None
