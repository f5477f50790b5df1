"""The numpy per-step paths of the Dubins filter against independent computations (torch or plain loops).

Covered: `PolyTrigDictionary.stack_np` and `features_and_jacobian_np` (any exponents), `predict_np`,
`ErrorBound.evaluate_np` (the line index for one query, the kd-tree otherwise; periodic coordinates, groups,
first-order terms), `as_state_array`, the backup's numpy formulas and the filter's constraint rows.
Agreement is asked to 1e-12 (relative) in float64, on batches of 1, 7 and 1000 states.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from kcbf import load_controller
from kcbf._validate import as_state_array, as_state_batch
from kcbf.bounds.error_bound import ErrorBound, _LineIndex
from kcbf.dictionaries.polytrig import PolyTrigDictionary, dubins_dictionary, monomial_dictionary
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter, distance_barrier_rows, normalise_rows
from kcbf.systems.symmetry import SE2Symmetry, TranslationSymmetry

RTOL = 1e-12
SIZES = (1, 7, 1000)


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


def _states(B: int, seed: int, v_lo: float = -0.15, v_hi: float = 0.15) -> np.ndarray:
    """(B, 4) Dubins states; a tenth of them stopped (v = 0, ties among the anchors)."""
    rng = np.random.default_rng(seed)
    x = np.c_[rng.uniform(-0.5, 0.5, B), rng.uniform(-0.3, 0.3, B), rng.uniform(v_lo, v_hi, B),
              rng.uniform(-np.pi, np.pi, B)]
    x[rng.random(B) < 0.1, 2] = 0.0
    return x


def _close(actual, desired, rtol=RTOL):
    """Elementwise |a - d| <= rtol |d| (+ a tiny floor for entries that are exactly zero in one of them)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    assert actual.shape == desired.shape
    floor = 1e-3 * rtol * max(float(np.max(np.abs(desired), initial=0.0)), 1e-300)
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=floor)


# ---- dictionary --------------------------------------------------------------------------------------------
def _reference_lift(d: PolyTrigDictionary, x: np.ndarray):
    """phi (B, D) and d phi/dx (B, D, n) by plain loops over states, features and coordinates."""
    E, kind, tc = d.E.numpy().astype(int), d.kind.numpy(), d.tcoord.numpy()
    B, n = x.shape
    z, J = np.zeros((B, d.D)), np.zeros((B, d.D, n))
    for b in range(B):
        for i in range(d.D):
            a = x[b, tc[i]]
            T, dT = [(1.0, 0.0), (math.cos(a), -math.sin(a)), (math.sin(a), math.cos(a))][kind[i]]
            mono = math.prod(x[b, l] ** E[i, l] for l in range(n))
            z[b, i] = mono * T
            for j in range(n):
                dm = E[i, j] * x[b, j] ** (E[i, j] - 1) if E[i, j] else 0.0
                dm *= math.prod(x[b, l] ** E[i, l] for l in range(n) if l != j)
                J[b, i, j] = dm * T + (mono * dT if (kind[i] and tc[i] == j) else 0.0)
    return z, J


def _random_dictionary(seed: int) -> PolyTrigDictionary:
    """n = 3: the state coordinates and random monomials (degree <= 4 per coordinate), random trig factors."""
    rng = np.random.default_rng(seed)
    n = 3
    rows = [list(r) for r in np.eye(n, dtype=int)] + [[0, 0, 0], [0, 0, 0]]
    trig, coord = ["none"] * n + ["cos", "sin"], [0] * n + [2, 1]
    for _ in range(14):
        rows.append(list(rng.integers(0, 5, n)))
        trig.append(str(rng.choice(["none", "cos", "sin"])))
        coord.append(int(rng.integers(0, n)))
    return PolyTrigDictionary(rows, trig, coord)


DICTIONARIES = {
    "dubins": (dubins_dictionary, 4),
    "monomial": (lambda: monomial_dictionary(5, 3, angle_coords=(2, 4)), 5),
    "random": (lambda: _random_dictionary(0), 3),
}


@pytest.mark.parametrize("name", list(DICTIONARIES))
@pytest.mark.parametrize("B", SIZES)
def test_lift_matches_torch_and_loops(name, B):
    make, n = DICTIONARIES[name]
    d = make()
    x = np.random.default_rng(B).normal(size=(B, n)) * 0.8
    z, J = d.features_and_jacobian_np(x)
    assert z.flags.c_contiguous and J.flags.c_contiguous and J.shape == (B, d.D, n)
    xt = torch.from_numpy(x)
    _close(z, d(xt).numpy())
    _close(J, d.jacobian(xt).numpy())
    s = d.stack_np(x)
    assert s.shape == (d.D, n + 1, B)
    np.testing.assert_array_equal(s[:, 0].T, z)
    np.testing.assert_array_equal(s[:, 1:].transpose(2, 0, 1), J)
    np.testing.assert_array_equal(d.forward_np(x), z)
    assert d.features_and_jacobian_np(x, jacobian=False)[1] is None
    m = min(B, 7)  # the loops are slow
    zr, Jr = _reference_lift(d, x[:m])
    _close(z[:m], zr)
    _close(J[:m], Jr)


def test_lift_plan_is_rebuilt_after_load_state_dict():
    d, other = dubins_dictionary(), _random_dictionary(1)
    x = np.random.default_rng(0).normal(size=(3, 4))
    before = d.features_and_jacobian_np(x)[1]  # builds the plan
    spec = d.spec()
    spec["exponents"][9][2] = 4  # v^4 cos(theta) instead of cos(theta), loaded from a state dict
    d.load_state_dict(PolyTrigDictionary.from_spec(spec).state_dict())
    after = d.features_and_jacobian_np(x)[1]
    assert not np.allclose(after, before)
    _close(after, d.jacobian(torch.from_numpy(x)).numpy())
    assert other.stack_np(x[:, :3]).shape == (other.D, 4, 3)


@pytest.mark.parametrize("name", list(DICTIONARIES))
def test_jacobian_sparsity_holds_and_the_sparse_stack_matches_the_stack(name):
    """Outside `jacobian_sparsity`'s rows the torch Jacobian is exactly 0, a constant column is the same at
    every state, and `sparse_stack_np` holds the entries of `stack_np` there."""
    make, n = DICTIONARIES[name]
    d = make()
    x = np.random.default_rng(3).normal(size=(200, n)) * 0.8
    J = d.jacobian(torch.from_numpy(x)).numpy()  # (B, D, n)
    rows, constant = d.jacobian_sparsity()
    s, P = d.stack_np(x), d.sparse_stack_np(x)
    _close(P[: d.D], s[:, 0])
    at = d.D
    for j in range(n):
        if rows[j] is None:
            np.testing.assert_array_equal(J[:, :, j], np.broadcast_to(constant[:, j], J[:, :, j].shape))
            continue
        off = np.setdiff1d(np.arange(d.D), rows[j])
        assert np.all(J[:, off, j] == 0) and not np.any(constant[:, j])
        _close(P[at : at + rows[j].size].T, J[:, rows[j], j])
        at += rows[j].size
    assert P.shape == (at, x.shape[0])
    if name == "dubins":  # X and Y enter as themselves: 49 of the 105 entries (docs/benchmarks.md)
        assert rows[0] is None and rows[1] is None and at == 49


@pytest.mark.parametrize("name", list(DICTIONARIES))
def test_batched_predict_through_the_sparsity_matches_torch(name, monkeypatch):
    """Batches from SPARSE_MIN_BATCH states on take `_predict_sparse`: C-contiguous arrays equal to the
    torch prediction and to the dense numpy path (1e-12 of |C_x A^k|'s row sums)."""
    from kcbf.koopman import model as model_module
    from kcbf.koopman.model import SPARSE_MIN_BATCH, KoopmanModel

    make, n = DICTIONARIES[name]
    d = make()
    rng = np.random.default_rng(4)
    A = rng.normal(size=(d.D, d.D))
    A *= 0.95 / np.abs(np.linalg.eigvals(A)).max()
    model = KoopmanModel(d, torch.from_numpy(A), 12)
    scale = np.abs(model._CA_flat).sum(1).max()
    for B in (SPARSE_MIN_BATCH - 1, SPARSE_MIN_BATCH, 1000):
        x = rng.normal(size=(B, n)) * 0.8
        xs, Q = model.predict_np(x)
        assert B < SPARSE_MIN_BATCH or (xs.flags.c_contiguous and Q.flags.c_contiguous)  # smaller: views
        assert xs.shape == (B, 13, n) and Q.shape == (B, 13, n, n)
        xt, Qt = model.predict(torch.from_numpy(x))
        np.testing.assert_allclose(xs, xt.numpy(), rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(Q, Qt.numpy(), rtol=0, atol=1e-12 * scale)
        with monkeypatch.context() as mp:
            mp.setattr(model_module, "SPARSE_MIN_BATCH", 10**9)
            xs0, Q0 = model.predict_np(x)
        np.testing.assert_allclose(xs, xs0, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(Q, Q0, rtol=0, atol=1e-13 * scale)


def test_batched_predict_follows_a_dictionary_reloaded_under_the_model():
    from kcbf.koopman.model import SPARSE_MIN_BATCH, KoopmanModel

    d = dubins_dictionary()
    A = np.eye(d.D) * 0.9
    model = KoopmanModel(d, torch.from_numpy(A), 3)
    x = _states(SPARSE_MIN_BATCH, seed=5)
    model.predict_np(x)  # builds the sparse plan
    spec = d.spec()
    spec["exponents"][1] = [2, 0, 0, 0]  # X^2 instead of X: column X is no longer constant
    spec["exponents"][5] = [1, 0, 0, 0]  # and the state coordinate X moves to feature 5
    d.load_state_dict(PolyTrigDictionary.from_spec(spec).state_dict())
    xs, Q = model.predict_np(x)
    assert d.jacobian_sparsity()[0][0] is not None
    _close(Q, torch.einsum("knd,bdm->bknm", model.CA, d.jacobian(torch.from_numpy(x))).numpy())


# ---- prediction --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("B", SIZES)
def test_predict_np_matches_torch(ctrl, B):
    x = _states(B, seed=10 + B)
    xs, Q = ctrl.model.predict_np(x)
    xt, Qt = ctrl.model.predict(torch.from_numpy(x))
    assert xs.shape == (B, ctrl.K + 1, 4) and Q.shape == (B, ctrl.K + 1, 4, 4)
    _close(xs, xt.numpy())
    _close(Q, Qt.numpy())
    if B > 1:  # one state at a time gives the same numbers
        x1, Q1 = ctrl.model.predict_np(x[B // 2:B // 2 + 1])
        _close(x1[0], xs[B // 2])
        _close(Q1[0], Q[B // 2])


def test_predict_np_of_a_huge_state_is_not_finite_and_the_bound_infinite(ctrl):
    x = np.array([[0.0, 0.0, 1e80, 0.0]])
    xs, Q = ctrl.model.predict_np(x)
    assert not np.all(np.isfinite(xs))
    e, info = ctrl.bound.evaluate_np(x, xs, ctrl.backup.certified_region_np(x))
    assert np.all(np.isinf(e)) and np.isinf(info["mu"][0]) and info["nearest"][0] == -1


def test_a_huge_state_in_a_large_batch_is_not_finite_and_leaves_the_others_alone(ctrl):
    """The batched path (B >= SPARSE_MIN_BATCH): the huge state's prediction is not finite and its bound is
    infinite; every other state's numbers are those of the batch without it."""
    from kcbf.koopman.model import SPARSE_MIN_BATCH

    x = _states(SPARSE_MIN_BATCH + 6, seed=21)
    big = x.copy()
    big[5] = [0.0, 0.0, 1e80, 0.0]
    with np.errstate(over="ignore", invalid="ignore"):
        xs, Q = ctrl.model.predict_np(big)
        e, info = ctrl.bound.evaluate_np(big, xs, ctrl.backup.certified_region_np(big))
    xs0, Q0 = ctrl.model.predict_np(x)
    assert not np.all(np.isfinite(xs[5])) and np.all(np.isinf(e[5]))
    keep = np.arange(len(x)) != 5
    np.testing.assert_array_equal(xs[keep], xs0[keep])
    np.testing.assert_array_equal(Q[keep], Q0[keep])
    assert np.isfinite(e[keep]).all()  # the other states lie in the certified region, near the data


# ---- error bound -------------------------------------------------------------------------------------------
def _embed(bound, x):
    cols = []
    for w, P, c in zip(bound.weights, bound.periods, bound.dcoords, strict=True):
        if P > 0:
            R = w * P / (2 * math.pi)
            ang = 2 * math.pi * x[:, c] / P
            cols += [R * np.cos(ang), R * np.sin(ang)]
        else:
            cols.append(w * x[:, c])
    return np.stack(cols, axis=1)


def _carry(sym, x, rel):
    """The symmetry's action by hand: x (n,), rel (K+1, p) -> (K+1, p)."""
    if isinstance(sym, SE2Symmetry):
        c, s = math.cos(x[sym.heading]), math.sin(x[sym.heading])
        p = x[list(sym.components)]
        return np.stack((p[0] + c * rel[:, 0] - s * rel[:, 1], p[1] + s * rel[:, 0] + c * rel[:, 1]), axis=1)
    if isinstance(sym, TranslationSymmetry):
        return x[list(sym.components)] + rel
    return rel


def _delta(bound, x, xa):
    d = x[bound.dcoords] - xa[bound.dcoords]
    for j, P in enumerate(bound.periods):
        if P > 0:
            d[j] -= P * math.floor(d[j] / P + 0.5)
    return d


def _reference_bound(bound, x, xs, in_region):
    """The bound by loops: x (B, n), xs (B, K+1, n) -> e (B, K+1), mu (B,), nearest (B,), parts."""
    B, K1, comps = x.shape[0], bound.K + 1, list(bound.components)
    e, mu, nearest = np.full((B, K1), np.inf), np.full(B, np.inf), np.full(B, -1)
    parts = {g: np.full((B, K1), np.inf) for g in bound.groups}
    sided = {g: cols[0] for g, cols in bound.groups.items() if len(cols) == 1}
    for g in sided:
        parts[g + "_below"], parts[g + "_above"] = np.full((B, K1), np.inf), np.full((B, K1), np.inf)
    tree = cKDTree(_embed(bound, bound.anchors))
    fo = bound.first_order
    fo_tree = cKDTree(_embed(bound, bound.anchors[fo["index"]])) if fo is not None else None
    for b in range(B):
        if not (in_region[b] and np.all(np.isfinite(x[b])) and np.all(np.isfinite(xs[b][:, comps]))):
            continue
        idx = np.atleast_1d(tree.query(_embed(bound, x[b:b + 1])[0], k=bound.n_candidates)[1])
        cands = []  # (model difference (K+1, p), flow / remainder term (K+1,))
        mus = []
        for a in idx:
            dist = np.abs(_delta(bound, x[b], bound.anchors[a]))
            diff = _carry(bound.symmetry, x[b], bound.rel_future[a]) - xs[b][:, comps]
            cands.append((diff, np.array([bound.gains[k] @ dist + bound.jump[k] for k in range(K1)])))
            mus.append(float(bound.weights @ dist))
        if fo is not None:
            C1 = min(bound.n_candidates, fo["index"].size)
            for jj in np.atleast_1d(fo_tree.query(_embed(bound, x[b:b + 1])[0], k=C1)[1]):
                a = fo["index"][jj]
                delta = _delta(bound, x[b], bound.anchors[a])
                lin = np.array([fo["S"][jj, k].astype(np.float64) @ delta for k in range(K1)])
                diff = _carry(bound.symmetry, x[b], bound.rel_future[a]) + lin - xs[b][:, comps]
                rem = 0.5 * fo["M"] * float(np.abs(delta) @ fo["weights"]) ** 2
                cands.append((diff, rem))

        e[b] = _best(cands, list(range(len(comps))))
        mu[b] = min(mus) if bound.dcoords else 0.0
        nearest[b] = idx[0]
        for g, cols in bound.groups.items():
            parts[g][b] = np.minimum(_best(cands, cols), e[b])
        for g, c in sided.items():  # x_hat - x <= flow - d and x - x_hat <= flow + d, d = carried - x_hat
            for side, sign in (("_below", -1.0), ("_above", 1.0)):
                one = np.array([fl + sign * df[:, c] for df, fl in cands])
                one = np.where(np.isnan(one), np.inf, one).min(axis=0)
                parts[g + side][b] = np.clip(one, 0.0, parts[g][b])
    return e, mu, nearest, parts


def _best(cands, cols):
    """Minimum over candidates (model difference, flow term) of ||difference[cols]|| + flow, NaN -> inf."""
    tot = np.array([np.linalg.norm(df[:, cols], axis=1) + fl for df, fl in cands])
    return np.where(np.isnan(tot), np.inf, tot).min(axis=0)


def _check_bound(bound, x, xs, in_region):
    e, info = bound.evaluate_np(x, xs, in_region)
    er, mur, nr, pr = _reference_bound(bound, x, xs, in_region)
    np.testing.assert_array_equal(np.isinf(e), np.isinf(er))
    fin = np.isfinite(er)
    _close(e[fin], er[fin])
    np.testing.assert_array_equal(np.isinf(info["mu"]), np.isinf(mur))
    _close(info["mu"][np.isfinite(mur)], mur[np.isfinite(mur)])
    np.testing.assert_array_equal(info["nearest"], nr)
    np.testing.assert_array_equal(info["far_from_data"], info["mu"] > bound.ood_distance)
    assert set(info.get("parts", {})) == set(pr) == set(bound.part_names())
    for g in pr:
        _close(info["parts"][g][fin], pr[g][fin])
    return e, info


@pytest.mark.parametrize("B", SIZES)
def test_evaluate_np_matches_loops(ctrl, B):
    x = _states(B, seed=20 + B)
    x[: max(1, B // 10), 2] *= 1.5  # some outside the certified region |v| <= v_max
    if B >= 7:
        x[1, 0] = np.nan  # a non-finite state: +inf, nothing else touched
    xs, _ = ctrl.model.predict_np(x)
    in_region = ctrl.backup.certified_region_np(x)
    e, info = _check_bound(ctrl.bound, x, xs, in_region)
    assert np.isinf(e[~in_region]).all()
    if B >= 7:
        assert np.isinf(e[1]).all() and info["nearest"][1] == -1


def test_single_state_path_agrees_with_the_tree_one_state_at_a_time(ctrl):
    """B = 1 takes the line index (one distance coordinate) unless ties need the kd-tree: both are exercised
    and every answer agrees with the loops and with the batched evaluation."""
    bound = ctrl.bound
    assert bound._line is not None
    x = _states(300, seed=5, v_lo=-0.02, v_hi=0.15)
    x[:20, 2] = bound.anchors[:20, 2]  # exactly on anchors
    x[20:40, 2] = bound.anchors[20:40, 2] + 1e-15
    xs, _ = ctrl.model.predict_np(x)
    ok = np.ones(len(x), dtype=bool)
    e_all, info_all = bound.evaluate_np(x, xs, ok)
    used = 0
    for i in range(len(x)):
        e1, info1 = _check_bound(bound, x[i:i + 1], xs[i:i + 1], ok[i:i + 1])
        _close(e1[0], e_all[i])
        assert info1["nearest"][0] == info_all["nearest"][i]
        used += bound._line.query(float(x[i, 2] * bound.weights[0]), bound.n_candidates) is not None
    assert 50 < used < len(x)  # both paths ran


def test_line_index_matches_a_kd_tree_or_declines():
    rng = np.random.default_rng(3)
    values = np.r_[np.zeros(300), rng.choice(np.linspace(-1, 1, 41), 200), rng.normal(size=500)]
    tree, line = cKDTree(values[:, None]), _LineIndex(values)
    answered = declined = 0
    for q in np.r_[rng.normal(size=400), np.linspace(-1, 1, 41), [0.0, 1e-300, -1e-9, 50.0, -50.0]]:
        for k in (1, 2, 8):
            got = line.query(float(q), k)
            d_tree, i_tree = tree.query([q], k=k)
            d2 = np.sort((values - q) ** 2)
            unique = d2[k - 1] < d2[k] and (k == 1 or d2[0] < d2[1])
            if got is None:
                assert not unique
                declined += 1
                continue
            answered += 1
            i_tree = np.atleast_1d(i_tree)
            assert got.shape == (1, k) and got[0, 0] == i_tree[0]
            assert set(got[0].tolist()) == set(i_tree.tolist())
    assert answered > 500 and declined > 20
    assert line.query(math.nan, 3) is None and line.query(math.inf, 3) is None
    small = _LineIndex(np.array([0.5, -1.0, 2.0]))
    np.testing.assert_array_equal(small.query(0.4, 3), [[0, 1, 2]])  # k = all points: only the first matters


def test_a_group_named_like_a_one_sided_part_is_refused():
    bound, _ = _synthetic_bound(False, False)
    assert bound.part_names() == ["x", "y", "x_below", "x_above", "y_below", "y_above"]
    sym = TranslationSymmetry(4, (0, 1), {})
    args = ((0, 1), sym, bound.anchors, bound.rel_future, bound.gains, bound.jump, True, bound.region_fn)
    with pytest.raises(ValueError, match="bound.groups: 'x_below'"):
        ErrorBound(*args, groups={"x": [0], "x_below": [1]})


def _synthetic_bound(periodic: bool, first_order: bool, seed: int = 0) -> tuple[ErrorBound, np.ndarray]:
    """A bound on random data: Translation symmetry on (X, Y), distance coords (v, theta), theta periodic
    or not, groups, optionally first-order terms. Returns it and a sample of states."""
    rng = np.random.default_rng(seed)
    N, K = 400, 5
    sym = TranslationSymmetry(4, (0, 1), {3: 2 * math.pi} if periodic else {})
    anchors = np.c_[rng.normal(size=(N, 2)), rng.uniform(-0.2, 0.2, N), rng.uniform(-np.pi, np.pi, N)]
    rel = np.cumsum(rng.normal(size=(N, K + 1, 2)) * 0.01, axis=1)
    rel -= rel[:, :1]
    gains = np.abs(rng.normal(size=(K + 1, 2)))
    jump = np.r_[0.0, np.full(K, 1e-4)]
    fo = None
    if first_order:
        idx = rng.choice(N, 60, replace=False)
        fo = {"index": idx, "S": rng.normal(size=(60, K + 1, 2, 2)).astype(np.float32),
              "M": np.abs(rng.normal(size=K + 1)), "weights": np.abs(rng.normal(size=2))}
    everywhere = lambda x: torch.ones(x.shape[0], dtype=bool)  # noqa: E731
    bound = ErrorBound((0, 1), sym, anchors, rel, gains, jump, True, everywhere, n_candidates=6,
                       ood_distance=0.1, first_order=fo, groups={"x": [0], "y": [1]})
    x = np.c_[rng.normal(size=(1000, 2)), rng.uniform(-0.25, 0.25, 1000), rng.uniform(-4, 4, 1000)]
    return bound, x


@pytest.mark.parametrize("periodic,first_order", [(True, False), (False, True), (True, True)])
@pytest.mark.parametrize("B", SIZES)
def test_evaluate_np_general_paths_match_loops(periodic, first_order, B):
    bound, x = _synthetic_bound(periodic, first_order)
    assert bound._line is None  # two search coordinates: the kd-tree
    x = x[:B]
    rng = np.random.default_rng(B)
    xs = x[:, None, :] + np.cumsum(rng.normal(size=(B, bound.K + 1, 4)) * 0.01, axis=1)
    in_region = rng.random(B) > 0.1
    if B >= 7:
        xs[2, 3, 0] = np.inf
    _check_bound(bound, x, xs, in_region)


# ---- input checks ------------------------------------------------------------------------------------------
BAD = [
    np.zeros((2, 4), dtype=np.float32),
    np.zeros((2, 3)),
    np.zeros(4),
    np.zeros((1, 2, 4)),
    np.zeros((0, 4)),
    np.array([[0.0, 1.0, np.nan, 0.0], [np.inf, 0, 0, 0]]),
    np.array([[0.0, 1.0, 2.0, 0.0], [0.0, 0, 0, -np.inf]]),
    [[0.0, 1.0, 2.0, 3.0]],
    "x",
]


@pytest.mark.parametrize("x", BAD, ids=range(len(BAD)))
def test_as_state_array_raises_like_as_state_batch(x):
    with pytest.raises(ValueError) as old:
        as_state_batch(x, 4, name="X0")
    with pytest.raises(ValueError) as new:
        as_state_array(x, 4, name="X0")
    assert str(new.value) == str(old.value) and str(new.value).startswith("X0: ")


def test_as_state_array_returns_numpy_without_copies():
    x = np.arange(8.0).reshape(2, 4)
    assert as_state_array(x, 4) is x
    t = torch.from_numpy(x.copy())
    out = as_state_array(t, 4)
    assert isinstance(out, np.ndarray) and np.shares_memory(out, t.numpy())
    y = np.array([[0.0, np.nan, 0.0, 0.0]])
    assert as_state_array(y, 4, allow_nonfinite=True) is y
    with pytest.raises(ValueError, match=r"first at index \(0, 1\)"):
        as_state_array(y, 4)


# ---- backup, rows and the filter ---------------------------------------------------------------------------
@pytest.mark.parametrize("B", SIZES)
def test_backup_numpy_formulas_match_torch(ctrl, B):
    x = _states(B, seed=30 + B)
    xt = torch.from_numpy(x)
    np.testing.assert_array_equal(ctrl.backup.pi_np(x), ctrl.backup(xt).numpy())
    h, g = ctrl.backup.terminal_barrier_np(x)
    ht, gt = ctrl.backup.terminal_barrier(xt)
    np.testing.assert_array_equal(h, ht.numpy())
    np.testing.assert_array_equal(g, gt.numpy())
    region = ctrl.backup.certified_region(xt).numpy()
    np.testing.assert_array_equal(ctrl.backup.certified_region_np(x), region)


def test_row_helpers_match_loops():
    rng = np.random.default_rng(4)
    N, M, K1, m = 3, 2, 5, 2
    d = rng.normal(size=(N, M, K1, 2))
    Bm = rng.normal(size=(N, 1, K1, 2, m))
    R = rng.uniform(0.1, 0.5, (N, M, K1))
    u_b = rng.normal(size=(N, 1, 1, m))
    a, b, h = distance_barrier_rows(d, Bm, R, u_b, 1.5)
    for i, j, k in np.ndindex(N, M, K1):
        hr = d[i, j, k] @ d[i, j, k] - R[i, j, k] ** 2
        ar = 2 * d[i, j, k] @ Bm[i, 0, k]
        _close(h[i, j, k], hr)
        _close(a[i, j, k], ar)
        _close(b[i, j, k], ar @ u_b[i, 0, 0] - 1.5 * hr)
    G = rng.normal(size=(N, 7, m))
    G[0, 3] = 0.0  # a zero row is divided by the floor
    bb = rng.normal(size=(N, 7))
    G2, b2 = G.copy(), bb.copy()
    normalise_rows(G2[:, :6], b2[:, :6], 1e-4)  # views, in place, as the multi-agent filter passes them
    s = np.maximum(np.linalg.norm(G[:, :6], axis=-1), 1e-4)
    _close(G2[:, :6], G[:, :6] / s[..., None])
    _close(b2[:, :6], bb[:, :6] / s)
    np.testing.assert_array_equal(G2[:, 6], G[:, 6])


def test_filter_rows_match_an_independent_assembly(ctrl):
    """The rows G u >= b of the filter against rows assembled from the torch prediction, the loop bound and
    the formulas of the module docstring."""
    obstacles = [CircleObstacle(0.5, 0.0, 0.05), CircleObstacle(-0.3, 0.2, 0.1)]
    f = RobustCBFFilter(ctrl, obstacles, alpha=2.0)
    margin = ctrl.system.max_speed * ctrl.Ts / 2
    checked = 0
    for x in _states(60, seed=6, v_lo=0.0, v_hi=0.15):
        u, info = f(x, np.array([0.05, 0.0]))
        if not info.in_region:
            continue
        xt = torch.from_numpy(x[None])
        xs_t, Q_t = ctrl.model.predict(xt)
        xs_np, _ = ctrl.model.predict_np(x[None])
        e = _reference_bound(ctrl.bound, x[None], xs_np, np.array([True]))[0][0]
        xs, Q = xs_t[0].numpy(), Q_t[0].numpy()
        gmat = ctrl.system.g(xt)[0].numpy()
        ub = ctrl.backup(xt)[0].numpy()
        rows = []
        for o in obstacles:
            for k in range(ctrl.K + 1):
                rho = 0.0 if k == 0 else e[k] + margin
                d = xs[k, :2] - np.array([o.cx, o.cy])
                h = d @ d - (o.r + rho) ** 2
                a = 2 * d @ Q[k, :2] @ gmat
                rows.append((a, a @ ub - 2.0 * h))
        hS, gS = ctrl.backup.terminal_barrier(xs_t[:, -1])
        a = gS[0].numpy() @ Q[-1] @ gmat
        rows.append((a, a @ ub - 2.0 * float(hS[0])))
        G = np.array([r[0] for r in rows])
        b = np.array([r[1] for r in rows])
        s = np.maximum(np.linalg.norm(G, axis=1), f.row_floor)
        np.testing.assert_allclose(f._G, G / s[:, None], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(f._b, b / s, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(f.last_prediction, xs_np[0])
        assert np.all(np.isfinite(u))
        checked += 1
    assert checked > 30


def test_filter_accepts_lists_tensors_and_single_row_batches(ctrl):
    f = RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0.0, 0.05)], alpha=2.0)
    x = np.array([0.1, 0.02, 0.08, 0.3])
    u0 = np.array([0.02, 0.1])
    ref, _ = f(x, u0)
    for xi in (x.tolist(), torch.from_numpy(x.copy()), x[None], torch.from_numpy(x[None].copy())):
        np.testing.assert_array_equal(f(xi, u0)[0], ref)
    with pytest.raises(ValueError, match="x: the filter takes one state"):
        f(np.stack([x, x]), u0)
    with pytest.raises(ValueError, match=r"x: contains NaN or inf \(first at index \(0, 3\)\)"):
        f(np.array([0.1, 0.0, 0.1, np.inf]), u0)
