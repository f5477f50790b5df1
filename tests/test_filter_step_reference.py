"""The Dubins filter step (`RobustCBFFilter.__call__`, its fast per-step paths) against a plain reference.

The reference recomputes every step the plain way: the prediction C_x A^k [phi | d phi/dx], then times
g(x) (the products of `KoopmanModel.predict_directions_np` for one state, written out: the batched path
rounds differently, by up to ~1e-8 in the rows, since C_x A^k is large), the error bound through the
batched (kd-tree) path of `ErrorBound.evaluate_np` (two copies of the state, so the one-state path is not
taken), the constraint rows in a Python loop over obstacles and steps, its own QP object, and the
invariant of `kcbf.safety.certify` written out. Over 2,400 seeded states (the data box, the obstacles'
neighbourhood and inside them, stopped and reversing cars, headings beyond the data's periods, states
outside the certified region) the filter must give the reference's input to 1e-12, the same fallback flag,
reason, status and certificate, and the same rows to 1e-12. An optimisation of the step that changes a
result fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kcbf import load_controller
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.certify import OUTSIDE_REGION, barrier_violation, rows_met
from kcbf.safety.filter import RobustCBFFilter
from kcbf.safety.qp import CBFQP

TOL = 1e-12
OBS = [CircleObstacle(0.5, 0.0, 0.05), CircleObstacle(0.2, 0.12, 0.03)]


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


def _states(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(2,400, 4) states and (2,400, 2) nominal inputs, seeded."""
    rng = np.random.default_rng(seed)
    box = np.c_[rng.uniform(-0.5, 0.6, 1200), rng.uniform(-0.25, 0.25, 1200), rng.uniform(-0.05, 0.16, 1200),
                rng.uniform(-1.0, 1.0, 1200)]
    ang, rad = rng.uniform(0, 2 * np.pi, 900), rng.uniform(0.0, 0.12, 900)
    near = np.c_[0.5 + rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-0.02, 0.16, 900),
                 rng.uniform(-3.0, 3.0, 900)]
    odd = np.c_[rng.uniform(-3, 3, 300), rng.uniform(-3, 3, 300), rng.uniform(-0.3, 0.3, 300),
                rng.uniform(-20, 20, 300)]
    X = np.concatenate([box, near, odd])
    U = rng.uniform(-1.0, 1.0, (len(X), 2)) * [0.5, 3.0]
    return X, U


def _reference_step(f: RobustCBFFilter, qp: CBFQP, x: np.ndarray, u0: np.ndarray):
    """The filter's step, written plainly -> (u, fallback, reason, status, G, b) (G, b None when no rows)."""
    ctrl, sysm = f.ctrl, f.system
    xn = x[None]
    g = sysm.g_np(xn)
    u_b = f.backup.pi_np(xn)[0]
    model, K1, n = ctrl.model, ctrl.K + 1, sysm.n
    with np.errstate(over="ignore", invalid="ignore"):  # C_x A^k [phi | d phi/dx], then the Jacobian part g
        shift = ctrl._shifts(xn)  # whole periods off a heading far from the data's (`Controller._shifts`)
        O = model._CA_flat @ model.dictionary.stack_np(xn if shift is None else xn - shift)[:, :, 0]
        xs, Qg = O[:, 0].reshape(K1, n), (O[:, 1:] @ g[0]).reshape(K1, n, -1)  # (K+1, n), (K+1, n, m)
        if shift is not None:
            xs = xs + shift
    x2 = np.concatenate([xn, xn])
    e, info = ctrl.bound.evaluate_np(x2, np.concatenate([xs[None], xs[None]]), ctrl.certified_region_np(x2))
    e = e[0]
    u_back = np.clip(u_b, f._u_min, f._u_max)

    def back(reason, status="not_solved"):
        return u_back, True, reason, status, None, None

    if f._unmet:
        return back(f._unmet)
    far = bool(info["far_from_data"][0])
    if not bool(info["in_region"][0]):
        return back(OUTSIDE_REGION)
    if f.ood == "refuse" and far:
        return back("state far from the training data (filter.ood=refuse)")
    if not (np.isfinite(xs).all() and np.isfinite(Qg).all() and np.isfinite(e).all()):
        return back("non-finite prediction or bound")
    rows_G, rows_b, hs, h_now = [], [], [], math.inf
    for o in f.obstacles:
        h_now = min(h_now, (x[0] - o.cx) ** 2 + (x[1] - o.cy) ** 2 - o.r**2)
        for k in range(K1):
            rho = 0.0 if k == 0 else e[k] + f.sample_margin
            dx, dy = xs[k, 0] - o.cx, xs[k, 1] - o.cy
            h = dx * dx + dy * dy - (o.r + rho) ** 2
            a = 2.0 * (dx * Qg[k, 0] + dy * Qg[k, 1])
            rows_G.append(a)
            rows_b.append(a @ u_b - f.alpha * h)
            hs.append((k, h))
    if f.terminal:
        hS, gS = f.backup.terminal_barrier_np(xs[-1:])
        a = gS[0] @ Qg[-1]
        rows_G.append(a)
        rows_b.append(a @ u_b - f.alpha * float(hS[0]))
    G, b = np.array(rows_G), np.array(rows_b)
    scale = np.maximum(np.sqrt((G * G).sum(axis=1)), f.row_floor)
    G, b = G / scale[:, None], b / scale
    min_h = min((h for _, h in hs), default=math.inf)
    h_k0 = min((h for k, h in hs if k == 0), default=math.inf)
    reason = barrier_violation(h_now, h_k0, min_h)
    if reason:
        return u_back, True, reason, "not_solved", G, b
    res = qp.solve(G, b, u0)
    if not res.ok:
        return u_back, True, f"QP failed ({res.status})", res.status, G, b
    u = np.clip(res.u, f._u_min, f._u_max)
    if not rows_met(G, b, u, f.slack_tol):
        return (u_back, True, f"no certified input (a row is missed beyond the relative tolerance "
                f"{f.slack_tol:g}; QP slack {res.slack:.3g})", res.status, G, b)
    return u, False, "", res.status, G, b


@pytest.mark.parametrize("backend", ["daqp", "active_set"])
def test_step_equals_reference(ctrl, backend):
    f = RobustCBFFilter(ctrl, OBS, alpha=2.0, backend=backend)
    qp = CBFQP(f.system.m, f.n_rows, f._u_min, f._u_max, slack_cost=1e6, backend=backend)
    X, U = _states(16)
    kinds = {"certified": 0, "fallback": 0, "active": 0}
    reasons = set()
    for x, u0 in zip(X, U, strict=True):
        u, info = f(x, u0)
        ur, fb, reason, status, G, b = _reference_step(f, qp, x, u0)
        assert info.fallback == fb and info.reason == reason, (x, info.reason, reason)
        assert info.status == status, (x, info.status, status)
        assert info.certificate == f.certificate
        np.testing.assert_allclose(u, ur, rtol=0, atol=TOL)
        if G is not None:
            np.testing.assert_allclose(f._G, G, rtol=TOL, atol=TOL)
            np.testing.assert_allclose(f._b, b, rtol=TOL, atol=TOL)
        kinds["fallback" if fb else "certified"] += 1
        kinds["active"] += (not fb) and info.n_active > 0
        reasons.add(reason.split(" (")[0][:30])
    # the states exercise the certified, active, and several fallback branches
    assert kinds["certified"] > 300 and kinds["fallback"] > 300 and kinds["active"] > 30, kinds
    assert len(reasons) >= 4, reasons
