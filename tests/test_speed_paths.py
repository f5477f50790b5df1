"""The fast paths of issue 16 against the paths they replace, by equality to stated tolerances (speed is
measured in bench/, never here):

- `Controller.predict` / `error_bound` / `predict_with_bound` through the numpy path (CPU batches of at most
  `FAST_PATH_MAX_BATCH` states) against the torch path;
- the swarm filter's neighbour pairs from a kd-tree against the N x N pruning rule, its present barriers,
  its vectorised nominal / DAQP answers against one `CBFQP.solve` per agent (and the other backends);
- DAQP's failures handed to Clarabel;
- crowded traffic of 200 robots (bench/bench_swarm.py): no collision in the true states.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kcbf import load_controller
from kcbf.export import FAST_PATH_MAX_BATCH
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.multi_agent import DecentralisedCBFFilter
from kcbf.safety.qp import CBFQP

XS_TOL = 1e-12  # m: the numpy and torch predictions (the same sums in another order)
Q_TOL = 1e-10  # the sensitivities (entries up to ~10)
BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture(scope="module")
def ckpt(small_dubins_checkpoint):
    return small_dubins_checkpoint


@pytest.fixture(scope="module")
def ctrl(ckpt):
    return load_controller(ckpt)


def _states(B: int, seed: int, spread: float = 0.6, heading: float = np.pi) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-spread, spread, (B, 2)), rng.uniform(-0.15, 0.15, B),
                 rng.uniform(-heading, heading, B)]


# ---- the public API ------------------------------------------------------------------------------------
@pytest.mark.parametrize("B", [1, 7, FAST_PATH_MAX_BATCH, FAST_PATH_MAX_BATCH + 1])
def test_public_api_equals_the_torch_path(ctrl, B):
    """Headings up to 40 rad: the periodic shift is exercised on both paths."""
    x = _states(B, B, heading=40.0)
    xt = torch.from_numpy(x)
    with torch.no_grad():
        xs_t, Q_t = ctrl._predict_torch(xt)
    e_t, info_t = ctrl.bound.evaluate_np(x, xs_t.numpy(), ctrl.certified_region_np(x))
    for arg in (xt, x, xt.clone().requires_grad_(True), torch.from_numpy(np.asfortranarray(x))):
        xs, Q = ctrl.predict(arg)
        assert xs.dtype == Q.dtype == torch.float64
        assert B > FAST_PATH_MAX_BATCH or (xs.is_contiguous() and Q.is_contiguous())
        assert xs.shape == (B, ctrl.K + 1, 4) and Q.shape == (B, ctrl.K + 1, 4, 4)
        torch.testing.assert_close(xs, xs_t, rtol=0, atol=XS_TOL)
        torch.testing.assert_close(Q, Q_t, rtol=0, atol=Q_TOL)
        xs2, Q2, e, info = ctrl.predict_with_bound(arg)
        torch.testing.assert_close(xs2, xs, rtol=0, atol=0)
        np.testing.assert_allclose(e.numpy(), e_t, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ctrl.error_bound(arg).numpy(), e_t, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(info["in_region"].numpy(), info_t["in_region"])
        np.testing.assert_allclose(info["mu"].numpy(), info_t["mu"], rtol=1e-12, atol=1e-15)


def test_one_state_error_bound_takes_the_filter_step_and_equals_the_torch_path(ctrl, monkeypatch):
    """`error_bound` of one state is the single-robot filter's compiled step (`step_one`): the same bound as
    the torch prediction through `evaluate_np`, inside the region, outside it (speed beyond v_max: +inf),
    with headings the periodic shift moves, and the general path's error for a NaN."""
    served = []
    orig = ctrl.step_one

    def spy(*args):
        out = orig(*args)
        served.append(out is not None)
        return out

    monkeypatch.setattr(ctrl, "step_one", spy)
    x = _states(60, 11, heading=40.0)
    x[:5, 2] = [0.3, -0.3, 0.16, 1e3, -0.151]  # beyond the backup's certified speed
    for row in x:
        xt = torch.from_numpy(row[None].copy())
        with torch.no_grad():
            xs_t, _ = ctrl._predict_torch(xt)
        e_t, _ = ctrl.bound.evaluate_np(row[None], xs_t.numpy(), ctrl.certified_region_np(row[None]))
        for arg in (xt, row[None].copy()):
            e = ctrl.error_bound(arg)
            assert e.shape == (1, ctrl.K + 1) and e.dtype == torch.float64
            np.testing.assert_allclose(e.numpy(), e_t, rtol=1e-9, atol=1e-12)
    assert len(served) == 120 and sum(served) >= 110  # (None only where the general path must answer)
    assert np.isinf(ctrl.error_bound(x[:1]).numpy()).all()
    with pytest.raises(ValueError, match="NaN or inf"):
        ctrl.error_bound(torch.tensor([[0.0, float("nan"), 0.0, 0.0]], dtype=torch.float64))


def test_small_batches_do_not_run_torch_and_large_ones_do(ctrl, monkeypatch):
    """Which path answers: a small CPU batch never reaches the torch model (so not torch's thread pool); a
    larger one does; the user's torch thread setting is left as it is."""
    calls = []
    orig = ctrl.model.predict

    def spy(*args, **kwargs):
        calls.append(args[0].shape[0])
        return orig(*args, **kwargs)

    monkeypatch.setattr(ctrl.model, "predict", spy)
    threads = torch.get_num_threads()
    ctrl.predict(torch.from_numpy(_states(FAST_PATH_MAX_BATCH, 0)))
    ctrl.error_bound(torch.from_numpy(_states(1, 0)))
    assert calls == []
    ctrl.predict(torch.from_numpy(_states(FAST_PATH_MAX_BATCH + 1, 0)))
    assert calls == [FAST_PATH_MAX_BATCH + 1]
    assert torch.get_num_threads() == threads


def test_step_quantities_with_directions_is_q_times_them(ctrl):
    for B in (1, 9):
        x = _states(B, 3)
        g = ctrl.system.g_np(x)
        xs, Q, e, _ = ctrl.step_quantities(x)
        xs2, Qg, e2, _ = ctrl.step_quantities(x, g)
        np.testing.assert_allclose(xs2, xs, rtol=0, atol=XS_TOL)
        np.testing.assert_allclose(Qg, Q @ g[:, None], rtol=0, atol=Q_TOL)
        np.testing.assert_allclose(e2, e, rtol=1e-9, atol=1e-12)


# ---- the swarm filter ----------------------------------------------------------------------------------
def _brute_force_pairs(filt, ctrl, X):
    """The kept pairs of the N x N rule (module docstring of kcbf.safety.multi_agent), from the
    controller's own quantities: {i: set of j}."""
    xs, Q, e, info = ctrl.step_quantities(X)
    ok = info["in_region"] & np.isfinite(xs).all(axis=(1, 2)) & np.isfinite(e).all(axis=1)
    rho = e + filt.sample_margin
    rho[:, 0] = 0.0
    rho_max = np.where(ok, rho[:, 1:].max(axis=1), 0.0)
    D = np.linalg.norm(X[:, None, :2] - X[None, :, :2], axis=-1)
    keep = ~(D > filt.prune_distance(rho_max))
    np.fill_diagonal(keep, False)
    return {i: set(np.flatnonzero(keep[i]).tolist()) for i in range(len(X))}


@pytest.mark.parametrize("seed", range(4))
def test_tree_pruning_keeps_the_pairs_of_the_n_by_n_rule(ctrl, seed):
    """60 robots over a few metres, some outside the bound's region (speed beyond v_max: rho_max 0)."""
    X = _states(60, seed, spread=1.5)
    X[::13, 2] = 0.3  # outside the certified region
    filt = DecentralisedCBFFilter(ctrl, 60, [], alpha=1.1)
    _, infos = filt(X, np.zeros((60, 2)))
    want = _brute_force_pairs(filt, ctrl, X)
    got = {i: set(nb.tolist()) for i, nb in enumerate(filt.last_neighbours)}
    assert got == want
    assert [i.extra["neighbours"] for i in infos] == [len(want[i]) for i in range(60)]
    assert sum(map(len, want.values())) > 60  # the case has pairs on both sides of the rule
    assert sum(i.extra["pruned"] for i in infos) > 60 * 30


def test_present_barriers_find_every_collision(ctrl):
    """Agents closer than d_min now fall back with the measured-state reason; the others not for that."""
    X = _states(40, 7)
    X[:, :2] = 0.3 * np.c_[np.arange(40) % 8, np.arange(40) // 8]  # a grid 0.3 m apart
    X[:, 2] = 0.0
    X[5, :2] = X[6, :2] + [0.1, 0.0]  # 0.1 m < d_min apart
    filt = DecentralisedCBFFilter(ctrl, 40, [], alpha=1.1)
    _, infos = filt(X, np.zeros((40, 2)))
    D = np.linalg.norm(X[:, None, :2] - X[None, :, :2], axis=-1) + np.eye(40) * 9
    colliding = set(np.flatnonzero((D < filt.d_min).any(axis=1)).tolist())
    assert colliding == {5, 6}
    for i, info in enumerate(infos):
        violates = info.fallback and "measured state violates" in info.reason
        assert violates == (i in colliding), (i, info.reason)


@pytest.mark.parametrize("obstacles", [[], [CircleObstacle(0.0, 0.0, 0.1)]])
def test_vectorised_answers_equal_one_qp_per_agent(ctrl, obstacles):
    """The nominal inputs and DAQP answers settled for all agents at once equal the hand-written exact
    active set (one CBFQP.solve per agent) to rounding, and Clarabel to interior-point accuracy; the same
    agents fall back."""
    rng = np.random.default_rng(5)
    lo, hi = ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy()
    filters = {b: DecentralisedCBFFilter(ctrl, 30, obstacles, alpha=1.1, backend=b)
               for b in ("daqp", "active_set", "clarabel")}
    intervened = 0
    for seed in range(6):
        X = _states(30, 100 + seed, spread=0.7)
        U0 = rng.uniform(lo, hi, (30, 2))
        out = {b: f(X, U0) for b, f in filters.items()}
        (Ud, idd), (Ua, ia), (Uc, ic) = out["daqp"], out["active_set"], out["clarabel"]
        assert [i.fallback for i in idd] == [i.fallback for i in ia] == [i.fallback for i in ic]
        np.testing.assert_allclose(Ud, Ua, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ud, Uc, rtol=0, atol=1e-6)
        for a, b in zip(idd, ia, strict=True):
            assert (a.status, a.n_active, a.extra) == (b.status, b.n_active, b.extra)
            if not a.fallback:
                np.testing.assert_array_equal(a.active, b.active)
        intervened += int((np.abs(Ud - np.clip(U0, lo, hi)) > 1e-9).any(axis=1).sum())
    assert intervened >= 10


# ---- DAQP hands over to Clarabel -----------------------------------------------------------------------
def test_daqp_failures_go_to_clarabel(monkeypatch):
    qp = CBFQP(2, 2, -np.ones(2), np.ones(2))
    G, b, u0 = np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.5, 0.2]), np.zeros(2)
    ref = CBFQP(2, 2, -np.ones(2), np.ones(2), backend="clarabel").solve(G, b, u0)
    res = qp.solve(G, b, u0)
    assert qp.last_path == "daqp" and res.ok
    np.testing.assert_allclose(res.u, [0.5, 0.2], rtol=0, atol=1e-12)
    for answer in ((np.zeros(2), -4), (np.zeros(2), -2), (np.full(2, np.nan), 1), (np.zeros(2), 1)):
        monkeypatch.setattr(qp, "daqp_raw", lambda G, b, u0, answer=answer: answer)
        res = qp.solve(G, b, u0)  # iteration limit, cycling, a NaN answer, an answer that misses the rows
        assert res.ok and qp.last_path == "clarabel"
        np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-8)

    def broken(G, b, u0):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(qp, "daqp_raw", broken)
    assert qp.solve(G, b, u0).ok and qp.last_path == "clarabel"


def test_daqp_infeasible_rows_need_the_slack():
    """Infeasible rows (and a zero row 0 u >= 0.5, which DAQP itself reports solved): Clarabel's slack."""
    qp = CBFQP(2, 2, -np.ones(2), np.ones(2))
    for G, b in ((np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.5, 0.0])),
                 (np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([0.5, -1.0]))):
        res = qp.solve(G, b, np.zeros(2))
        assert qp.last_path == "clarabel" and res.ok and res.slack > 0.1


# ---- crowded traffic -----------------------------------------------------------------------------------
def _bench_swarm():
    sys.path.insert(0, str(BENCH))  # bench_swarm imports its sibling `common`
    try:
        spec = importlib.util.spec_from_file_location("bench_swarm", BENCH / "bench_swarm.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(BENCH))
    return mod


def test_crowded_traffic_of_200_robots_has_no_collision(ctrl):
    """bench/bench_swarm.py's traffic at the 10-robot swap's density, 120 control steps: no pair of true
    states closer than d_min at any inner step, and the robots move (the filter does not just stop them)."""
    row = _bench_swarm().run_traffic(ctrl, 200, steps=120, warmup=0)
    assert row["collisions"] == 0 and row["min_distance_m"] >= 0.16
    assert row["neighbours_mean"] > 3  # crowded
    assert row["fallback_agent_steps"] < 0.1 * 200 * 60
    assert row["goals_reached"] >= 1


def test_single_thread_matmul_is_the_product_in_column_blocks():
    import numpy as np

    from kcbf.koopman import model as km

    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(68, 21)), rng.normal(size=(21, 5003))
    out = km.single_thread_matmul(A, B)
    width = km.SINGLE_THREAD_MACS // (68 * 21)
    assert 5003 > width > 1  # several blocks, the last one short
    np.testing.assert_allclose(out, A @ B, rtol=1e-13, atol=1e-12)
    small = B[:, :width]
    np.testing.assert_array_equal(km.single_thread_matmul(A, small), A @ small)
