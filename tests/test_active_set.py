"""The exact dual active-set solver (kcbf.safety.active_set) and the CBFQP backend built on it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from kcbf.safety.active_set import nearest_point
from kcbf.safety.qp import CBFQP, project_halfspace


def _random_rows(rng, m: int, r: int, feasible: bool | None = None):
    """Rows A v >= c: normalised random normals, some duplicated / zeroed / parallel (degenerate)."""
    A = rng.standard_normal((r, m))
    if rng.random() < 0.3:
        A[rng.random(A.shape) < 0.4] = 0.0
    if r >= 4 and rng.random() < 0.3:
        A[1] = A[0]
        A[2] = 2.5 * A[0]  # parallel, other scale
    A /= np.maximum(np.linalg.norm(A, axis=1), 1e-3)[:, None]
    v_in = rng.uniform(-1, 1, m)
    if feasible is None:
        c = A @ v_in - rng.uniform(-0.4, 1.0, r)
    elif feasible:
        c = A @ v_in - rng.uniform(0.0, 1.0, r)
    else:
        c = A @ v_in - rng.uniform(0.0, 1.0, r)
        c = np.r_[c, -c[0] + 0.5]
        A = np.vstack([A, -A[0]])  # A_0 v >= c_0 and -A_0 v >= 0.5 - c_0: empty
        if not np.any(A[0]):
            c[0] = 0.3  # 0 v >= 0.3
    return A, c


def _lp_infeasible(A, c) -> bool:
    """Independent check: scipy's HiGHS says {v : A v >= c} is empty."""
    res = linprog(np.zeros(A.shape[1]), A_ub=-A, b_ub=-c, bounds=[(None, None)] * A.shape[1], method="highs")
    return res.status == 2


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
def test_solutions_meet_the_kkt_conditions(m):
    """The solver's claim is exactness: primal feasibility, v = A_act^T lam with lam >= 0 (stationarity of
    1/2 ||v||^2), and the active rows met with equality. Infeasibility claims are checked by an LP."""
    rng = np.random.default_rng(m)
    n_solved = n_infeasible = n_active = 0
    for _ in range(300):
        A, c = _random_rows(rng, m, int(rng.integers(1, 40)), feasible=True if rng.random() < 0.6 else None)
        v, act, lam, status = nearest_point(A, c)
        if status == "solved":
            n_solved += 1
            n_active += len(act) > 0
            assert np.all(A @ v >= c - 1e-10 * np.maximum(1, np.abs(c)))
            lam = np.asarray(lam)
            assert np.all(lam >= -1e-12)
            np.testing.assert_allclose(v, A[act].T @ lam if act else 0.0, rtol=0, atol=1e-10)
            np.testing.assert_allclose(A[act] @ v, c[act], rtol=0, atol=1e-10)
            assert len(act) <= m
            if act:
                assert np.linalg.matrix_rank(A[act]) == len(act)
        else:
            assert status == "infeasible", status
            n_infeasible += 1
            assert _lp_infeasible(A, c)
    assert n_solved > 50 and n_infeasible > 20 and n_active > 30  # every branch was exercised


def test_infeasible_rows_are_reported():
    rng = np.random.default_rng(5)
    for _ in range(50):
        A, c = _random_rows(rng, 3, 10, feasible=False)
        assert nearest_point(A, c)[3] == "infeasible"
    A = np.array([[0.0, 0.0]])
    assert nearest_point(A, np.array([1.0]))[3] == "infeasible"  # 0 v >= 1
    assert nearest_point(A, np.array([-1.0]))[3] == "solved"  # 0 v >= -1


def test_closed_forms():
    # a single half-space: the projection formula
    g, b = np.array([3.0, 4.0]), 5.0
    v, act, lam, status = nearest_point(g[None], np.array([b]))
    assert status == "solved" and act == [0]
    np.testing.assert_allclose(v, project_halfspace(g, b, np.zeros(2)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(lam, [b / 25.0], rtol=1e-14)  # v = lam g, so lam = b / ||g||^2
    # the corner of a quadrant: v >= (1, 2) componentwise
    v, act, _, status = nearest_point(np.eye(2), np.array([1.0, 2.0]))
    assert status == "solved" and sorted(act) == [0, 1]
    np.testing.assert_allclose(v, [1.0, 2.0], rtol=0, atol=1e-15)
    # a row met at v = 0 changes nothing
    v, act, _, _ = nearest_point(np.array([[1.0, 1.0], [1.0, -1.0]]), np.array([-1.0, 1.0]))
    np.testing.assert_allclose(v, [0.5, -0.5], rtol=0, atol=1e-15)
    assert act == [1]


def test_iteration_limit_is_reported():
    A, c = np.eye(3), np.ones(3)
    assert nearest_point(A, c, max_iter=2)[3] == "iteration_limit"
    assert nearest_point(A, c)[3] == "solved"


# ---- the CBFQP backends on the exact path (DAQP, the default, and this module) ------------------------
def test_the_default_backend_is_daqp():
    assert CBFQP(2, 3, -np.ones(2), np.ones(2)).backend == "daqp"


@pytest.mark.parametrize("backend", ["daqp", "active_set"])
def test_backend_matches_clarabel_and_hands_it_the_infeasible_problems(backend):
    rng = np.random.default_rng(3)
    m, n_c = 4, 24
    lo, hi = -2.0 * np.ones(m), 2.0 * np.ones(m)
    fast, ref = CBFQP(m, n_c, lo, hi, backend=backend), CBFQP(m, n_c, lo, hi, backend="clarabel")
    paths = set()
    for k in range(120):
        G = rng.standard_normal((n_c, m))
        G /= np.linalg.norm(G, axis=1)[:, None]
        b = G @ rng.uniform(-1, 1, m) - rng.uniform(-0.5 if k % 3 == 0 else 0.0, 1.0, n_c)
        u0 = rng.uniform(-3, 3, m)
        ra, rc = fast.solve(G, b, u0), ref.solve(G, b, u0)
        paths.add(fast.last_path)
        assert ra.ok and rc.ok
        if fast.last_path in (backend, "nominal"):
            assert ra.slack == 0.0 and rc.slack < 1e-7
            np.testing.assert_allclose(ra.u, rc.u, rtol=0, atol=1e-6)
            assert np.all(ra.u >= lo - 1e-12) and np.all(ra.u <= hi + 1e-12)
        else:  # needs the slack: the same Clarabel problem answers
            assert rc.slack > 1e-7
            np.testing.assert_allclose(ra.slack, rc.slack, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(ra.u, rc.u, rtol=0, atol=1e-8)
    assert paths == {backend, "clarabel"}


def test_backend_uses_clarabel_when_the_active_set_cannot_finish(monkeypatch):
    import kcbf.safety.active_set as mod

    qp = CBFQP(2, 1, -np.ones(2), np.ones(2), backend="active_set")

    def unfinished(A, c, **kw):
        return np.full(2, np.nan), [], [], "iteration_limit"

    monkeypatch.setattr(mod, "nearest_point", unfinished)
    # (the backend calls it through the module, so the patch reaches it)
    res = qp.solve(np.array([[1.0, 0.0]]), np.array([0.5]), np.zeros(2))
    assert res.ok and qp.last_path == "clarabel"
    np.testing.assert_allclose(res.u, [0.5, 0.0], rtol=0, atol=1e-7)


@pytest.mark.parametrize("backend", ["clarabel", "cvxpy"])
def test_interior_point_answers_are_polished_to_the_kkt_point(backend):
    """u0 on the box edge (a weakly active bound, zero multiplier): interior-point solvers stop ~1e-5 inside
    the box there; the polished answer is the exact solution, as the active-set path gives."""
    qp = CBFQP(2, 1, -np.ones(2), np.ones(2), backend=backend)
    res = qp.solve(np.array([[0.0, 1.0]]), np.array([0.5]), np.array([1.0, 0.0]))
    assert res.ok
    np.testing.assert_allclose(res.u, [1.0, 0.5], rtol=0, atol=1e-10)
    rng = np.random.default_rng(9)
    fast = CBFQP(3, 12, -np.ones(3), np.ones(3))
    slow = CBFQP(3, 12, -np.ones(3), np.ones(3), backend=backend)
    for _ in range(40):
        G = rng.standard_normal((12, 3))
        b = G @ rng.uniform(-0.5, 0.5, 3) - rng.uniform(0.0, 1.0, 12)
        u0 = np.clip(rng.uniform(-1.5, 1.5, 3), -1, 1)  # often exactly on the box edge
        ra, rs = fast.solve(G, b, u0), slow.solve(G, b, u0)
        np.testing.assert_allclose(rs.u, ra.u, rtol=0, atol=1e-9)
