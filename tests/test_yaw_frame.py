"""`YawFrameModel` (kcbf/koopman/frame.py): predictions of a quadrotor's backup from its canonical state
(p_xy = 0, v_xy in the heading frame, psi = 0), carried back to the world. Checked: the chain-rule
sensitivities against central differences of the predictions, the identity at the canonical state itself
(closed form of the invariant columns), exact equivariance under rotations about z and horizontal
translations (states and sensitivities), the simulator's own equivariance and the wrapper's accuracy on
yawed hover-PD backups against `rollout_np` truth (a 47-function EDMD model fitted on |psi| < 0.05 only), the
delegation to the wrapped model, and the checkpoint (frame restored, predictions identical, calibrated
margins read at the canonical state). float64, ground effect off, explicit tolerances."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
from _helpers import quad_starts

from kcbf.backup import HoverPD
from kcbf.data.landing import rollout_np
from kcbf.dictionaries import quadrotor_dictionary
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.frame import YawFrameModel
from kcbf.systems import Quadrotor

TS, TS_INNER, K = 0.01, 1e-3, 30
POS, VEL, YAW = [0, 1], [6, 7], 5


@pytest.fixture(scope="module")
def world():
    system = Quadrotor(ground_effect=False)
    return system, HoverPD(system, land_altitude=None)


def _states(rng, B, psi=0.05):
    """Backup starts (`quad_starts`) with |psi| < psi."""
    return quad_starts(rng, B, psi=psi)


@pytest.fixture(scope="module")
def model(world):
    """EDMD (ridge 1e-6, constant row fixed) of the 47 functions on 200 hover-PD backups of 0.3 s, all
    starting with |psi| < 0.05: a world-frame model that has only seen psi ~ 0."""
    system, backup = world
    tr = rollout_np(system, backup, _states(np.random.default_rng(0), 200), TS_INNER, TS, 31)
    d = quadrotor_dictionary(47)
    Z, Zp = d.forward_np(tr[:, :-1].reshape(-1, 16)), d.forward_np(tr[:, 1:].reshape(-1, 16))
    A = fit_edmd(Z, Zp, ridge=1e-6, fixed_rows={0: np.eye(47)[0]})
    return KoopmanModel(d, torch.from_numpy(A), K)


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _move(x, a, shift):
    """g x: turn about z by a (velocity rotated, yaw + a) and translate horizontally: x (..., 16)."""
    y = np.array(x, dtype=np.float64, copy=True)
    R = _rot(a)
    y[..., POS] = x[..., POS] @ R.T + shift
    y[..., VEL] = x[..., VEL] @ R.T
    y[..., YAW] = x[..., YAW] + a
    return y


def _linear_part(a):
    """G_a (16, 16): the derivative of g (rotation of p_xy and v_xy, identity elsewhere)."""
    G = np.eye(16)
    G[np.ix_(POS, POS)] = _rot(a)
    G[np.ix_(VEL, VEL)] = _rot(a)
    return G


def _yawed(seed, psis=(0.27, -0.5, 1.0), per=3):
    x = _states(np.random.default_rng(seed), per * len(psis))
    x[:, YAW] = np.repeat(psis, per)
    return x


# ------------------------------------------------------------------------------------------- sensitivities
def test_sensitivities_match_central_differences(model):
    """Q_k = dx_hat_k/dx (the chain rule through c(x) and the carry-back) == central differences of xs,
    h = 1e-6 per coordinate (positions, yaw and planar velocities included), at psi = 0.27, -0.5, 1.0."""
    y = YawFrameModel(model)
    x = _yawed(1)
    xs, Q = y.predict_np(x)
    assert xs.shape == (len(x), K + 1, 16) and Q.shape == (len(x), K + 1, 16, 16)
    h = 1e-6
    fd = np.empty_like(Q)
    for j in range(16):
        xp, xm = x.copy(), x.copy()
        xp[:, j] += h
        xm[:, j] -= h
        fd[..., j] = (y.predict_np(xp)[0] - y.predict_np(xm)[0]) / (2 * h)
    # per output row relative to its magnitude; the rounding of xs (~500 rad/s rotor speeds) is ~1e-13 / h
    scale = np.abs(Q).max(axis=-1, keepdims=True) + 1e-3
    err = np.abs(fd - Q) / scale
    assert err.max() < 1e-6, err.max()
    # the rotation terms are really exercised: d p_k / d psi and d v_k / d psi are not small
    assert np.abs(Q[:, -1, 0:2, YAW]).max() > 1e-2 and np.abs(Q[:, -1, 6:8, YAW]).max() > 1e-2


def test_canonical_state_is_the_heading_frame(model):
    """c(x): p_xy = 0, v_xy = Rz(-psi) v_xy, psi = 0, every other coordinate untouched; c(c(x)) = c(x)."""
    y = YawFrameModel(model)
    x = _yawed(2)
    c = y.canonical_np(x)
    assert (c[:, POS] == 0).all() and (c[:, YAW] == 0).all()
    for b in range(len(x)):
        np.testing.assert_allclose(c[b, VEL], _rot(-x[b, YAW]) @ x[b, VEL], rtol=0, atol=1e-15)
    other = [j for j in range(16) if j not in POS + VEL + [YAW]]
    np.testing.assert_array_equal(c[:, other], x[:, other])
    np.testing.assert_array_equal(y.canonical_np(c), c)
    np.testing.assert_array_equal(x, _yawed(2))  # the input is not modified


def test_identity_at_the_canonical_state(model):
    """At psi = 0, p_xy = 0 the wrapper's predictions are the model's, exactly; so are the sensitivities in
    every column but p_xy and psi (to rounding), which are the symmetry's: d x_k/d p_xy = (I on p_xy), and
    d x_k/d psi = (-p~_y, p~_x | -v~_y, v~_x | 1) + Q~_k[:, v] (v_y, -v_x)."""
    y = YawFrameModel(model)
    x = _states(np.random.default_rng(3), 8)
    x[:, POS] = 0.0
    x[:, YAW] = 0.0
    (xs, Q), (xm, Qm) = y.predict_np(x), model.predict_np(x)
    np.testing.assert_array_equal(xs, xm)
    keep = [j for j in range(16) if j not in POS + [YAW]]
    np.testing.assert_array_equal(Q[..., keep], Qm[..., keep])
    ref_p = np.zeros((16, 2))
    ref_p[POS, [0, 1]] = 1.0
    np.testing.assert_array_equal(Q[..., POS], np.broadcast_to(ref_p, Q[..., POS].shape))
    gen = np.zeros(xm.shape)
    gen[..., 0], gen[..., 1] = -xm[..., 1], xm[..., 0]
    gen[..., 6], gen[..., 7] = -xm[..., 7], xm[..., 6]
    gen[..., YAW] = 1.0
    dv = np.stack((x[:, 7], -x[:, 6]), -1)  # d(Rz(psi)^T v)/dpsi at psi = 0
    ref_y = gen + np.einsum("bkij,bj->bki", Qm[..., VEL], dv)
    # the wrapper multiplies dc/dx into the dictionary's Jacobian before the GEMM: rounding differs
    np.testing.assert_allclose(Q[..., YAW], ref_y, rtol=1e-12, atol=1e-12 * np.abs(ref_y).max())


@pytest.mark.parametrize("a,shift", [(0.3, (0.4, -1.1)), (-1.2, (2.0, 0.5)), (2.5, (-3.0, 7.0))])
def test_predictions_are_equivariant(model, a, shift):
    """x_hat(g x) = g x_hat(x) (positions turned and moved, velocities turned, psi + a, the rest equal) and
    Q(g x) = G_a Q(x) G_a^T, to 1e-12 relative to the magnitudes."""
    y = YawFrameModel(model)
    x = _yawed(4)
    gx = _move(x, a, np.asarray(shift))
    (xs, Q), (xs_g, Q_g) = y.predict_np(x), y.predict_np(gx)
    ref = _move(xs, a, np.asarray(shift))
    scale = np.maximum(np.abs(ref), 1.0)
    assert (np.abs(xs_g - ref) <= 1e-12 * scale).all(), np.max(np.abs(xs_g - ref) / scale)
    G = _linear_part(a)
    ref_Q = G @ Q @ G.T
    assert np.allclose(Q_g, ref_Q, rtol=0, atol=1e-12 * np.abs(ref_Q).max())
    # the world-frame model itself is not equivariant (it was fitted at psi ~ 0 only)
    xw, _ = model.predict_np(x)
    xw_g, _ = model.predict_np(gx)
    assert np.abs(xw_g[..., :3] - _move(xw, a, np.asarray(shift))[..., :3]).max() > 1e-2


# ------------------------------------------------------------------------------------------- simulator
def test_yawed_backups_against_the_simulator(world, model):
    """The simulator's flow is equivariant (a yawed start's truth is the canonical start's truth turned and
    moved back, to rounding); the wrapper's prediction at a yawed start (psi = 0.6) is the model's at the
    canonical state carried back, and much closer to the truth than the world-frame prediction."""
    system, backup = world
    y = YawFrameModel(model)
    x = _states(np.random.default_rng(5), 20)
    x[:, YAW] = 0.6
    c = y.canonical_np(x)
    truth = rollout_np(system, backup, x, TS_INNER, TS, K + 1)
    truth_c = rollout_np(system, backup, c, TS_INNER, TS, K + 1)
    carried = np.stack([_move(truth_c[b], 0.6, x[b, POS]) for b in range(len(x))])
    np.testing.assert_allclose(carried, truth, rtol=1e-12, atol=1e-10)
    xs, _ = y.predict_np(x)
    pc, _ = model.predict_np(c)
    ref = np.stack([_move(pc[b], 0.6, x[b, POS]) for b in range(len(x))])
    np.testing.assert_allclose(xs, ref, rtol=1e-13, atol=1e-12)
    xw, _ = model.predict_np(x)
    e_yaw = np.linalg.norm(xs[..., :3] - truth[..., :3], axis=-1).max(1)  # position, worst k
    e_world = np.linalg.norm(xw[..., :3] - truth[..., :3], axis=-1).max(1)
    assert np.median(e_yaw) < 0.02 and e_yaw.max() < 0.1, (np.median(e_yaw), e_yaw.max())
    assert np.median(e_world) > 5 * np.median(e_yaw), (np.median(e_world), np.median(e_yaw))
    v_yaw = np.linalg.norm(xs[..., 6:9] - truth[..., 6:9], axis=-1).max(1)
    v_world = np.linalg.norm(xw[..., 6:9] - truth[..., 6:9], axis=-1).max(1)
    assert np.median(v_world) > 5 * np.median(v_yaw)


# ------------------------------------------------------------------------------------------- wrapper
def test_torch_wrapper_and_delegation(model):
    """`predict` (torch in, torch out) == predict_np; K, n, A, dictionary, norms, spectral_summary come from
    the wrapped model; the wrapper survives copy and pickle (no __getattr__ recursion)."""
    y = YawFrameModel(model)
    x = _yawed(6)
    xs, Q = y.predict_np(x)
    xt, Qt = y.predict(torch.from_numpy(x))
    assert xt.dtype == torch.float64
    np.testing.assert_array_equal(xt.numpy(), xs)
    np.testing.assert_array_equal(Qt.numpy(), Q)
    xt2, none = y.predict(torch.from_numpy(x), with_sensitivity=False)
    assert none is None and torch.equal(xt2, xt)
    assert y.frame == "yaw" and y.K == K and y.n == 16 and y.A is model.A and y.dictionary is model.dictionary
    assert torch.equal(y.norms((0, 1, 2)), model.norms((0, 1, 2)))
    assert y.spectral_summary() == model.spectral_summary()
    for y2 in (copy.deepcopy(y), pickle.loads(pickle.dumps(y))):
        np.testing.assert_array_equal(y2.predict_np(x)[0], xs)
    with pytest.raises(AttributeError):
        _ = y.no_such_attribute


# ------------------------------------------------------------------------------------------- checkpoint
def _margin(support):
    """Split-conformal margins with a region on the yaw (psi in [-0.1, 0.1]), one on the rest of z <= 0.8."""
    from kcbf.bounds.conformal import ConformalMargin

    regions = [{"name": "level", "box": {YAW: [-0.1, 0.1]}}, {"name": "low", "box": {2: [0.0, 0.8]}}]
    sigma = np.stack([np.full((2, K + 1), 0.01), np.full((2, K + 1), 0.05)]) * (1 + np.arange(K + 1))
    return ConformalMargin({"xy": [0, 1], "z": [2]}, regions, sigma, [2.0, 3.0], [100, 100], 0.9,
                           support=support)


def test_checkpoint_restores_the_frame_and_reads_margins_at_the_canonical_state(world, model, tmp_path):
    """Controller(YawFrameModel) -> save -> load_controller: koopman.frame = "yaw", the wrapper is rebuilt,
    predictions bit-identical; margins_np(x) = margin.evaluate_np(c(x)) (finite for a turned and moved
    start whose world-frame state lies outside the margins' support); a world-frame controller reads them
    at x; an unknown frame is refused."""
    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.export import CheckpointError, Controller, load_controller, read_checkpoint, save_checkpoint

    system, backup = world
    y = YawFrameModel(model)
    x0 = _states(np.random.default_rng(7), 6)
    win = rollout_np(system, backup, x0, TS_INNER, TS, K + 1)
    sym = system.symmetry("translation_xy")
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win),
                       torch.ones(K + 1, len(sym.distance_coords), dtype=torch.float64),
                       torch.zeros(K + 1, dtype=torch.float64), False, backup.certified_region)
    lo, hi = np.full(16, -np.inf), np.full(16, np.inf)
    lo[POS + [YAW]], hi[POS + [YAW]] = -0.1, 0.1  # the canonical states' p_xy and psi only
    margin = _margin(np.stack((lo, hi)))
    ctrl = Controller(system, backup, y, bound, TS, TS_INNER, margin=margin)
    path = ctrl.save(tmp_path / "yaw.pt")
    assert read_checkpoint(path)["koopman"]["frame"] == "yaw"
    ctrl2 = load_controller(path, system="quadrotor")
    assert isinstance(ctrl2.model, YawFrameModel) and ctrl2.model.frame == "yaw"
    x = _yawed(8)
    x[:, POS] += 5.0
    xs, Q = y.predict_np(x)
    xs2, Q2 = ctrl2.model.predict_np(x)
    np.testing.assert_array_equal(xs2, xs)
    np.testing.assert_array_equal(Q2, Q)
    np.testing.assert_array_equal(ctrl2.step_quantities(x)[0], xs)
    m = ctrl2.margins_np(x)
    np.testing.assert_array_equal(m, margin.evaluate_np(y.canonical_np(x)))
    np.testing.assert_array_equal(m, ctrl.margins_np(x))
    assert np.isfinite(m).all()
    np.testing.assert_array_equal(m[:, :, 0], np.broadcast_to(2.0 * margin.sigma[0, 0], m[:, :, 0].shape))
    assert np.isinf(margin.evaluate_np(x)).all()  # read at x itself: outside the support
    # in the world frame: margins read at x, the prediction is the wrapped model's
    ctrl_w = load_controller(Controller(system, backup, model, bound, TS, TS_INNER, margin=margin)
                             .save(tmp_path / "world.pt"))
    assert isinstance(ctrl_w.model, KoopmanModel) and read_checkpoint(tmp_path / "world.pt")["koopman"][
        "frame"] == "world"
    assert np.isinf(ctrl_w.margins_np(x)).all()
    np.testing.assert_array_equal(ctrl_w.model.predict_np(x)[0], model.predict_np(x)[0])
    state = ctrl.state()
    state["koopman"]["frame"] = "body"
    with pytest.raises(CheckpointError, match="unknown prediction frame 'body'"):
        load_controller(save_checkpoint(state, tmp_path / "bad.pt"))


def test_calibrated_margins_with_at_follow_the_canonical_state(world, model):
    """calibrate_conformal(at=c): regions and support are computed from the canonical starts (p_xy = psi = 0
    in the support box), so margins_np is finite at a calibration start turned and moved anywhere, and
    equal to the margins at the start itself."""
    from kcbf.bounds.conformal import calibrate_conformal
    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.export import Controller

    system, backup = world
    y = YawFrameModel(model)
    x0 = _states(np.random.default_rng(9), 120, psi=1.0)
    x0[:, POS] = np.random.default_rng(10).uniform(-3, 3, (120, 2))
    win = rollout_np(system, backup, x0, TS_INNER, TS, K + 1)
    regions = [{"name": "low", "box": {2: [0.0, 1.0]}}, {"name": "rest", "box": {}}]
    margin = calibrate_conformal(lambda s: y.predict_np(s)[0], win, np.arange(120), {"xy": [0, 1], "z": [2]},
                                 regions, level=0.8, at=y.canonical_np, support_pad=0.01)
    np.testing.assert_array_equal(margin.support[:, POS + [YAW]], 0.0)
    sym = system.symmetry("translation_xy")
    bound = ErrorBound(sym.components, sym, win[:6, 0], sym.relative(win[:6]),
                       torch.ones(K + 1, len(sym.distance_coords), dtype=torch.float64),
                       torch.zeros(K + 1, dtype=torch.float64), False, backup.certified_region)
    ctrl = Controller(system, backup, y, bound, TS, TS_INNER, margin=margin)
    starts = win[:10, 0]
    moved = _move(starts, 0.8, np.array([10.0, -4.0]))
    m, m_moved = ctrl.margins_np(starts), ctrl.margins_np(moved)
    assert np.isfinite(m).all() and (m > 0).all()
    np.testing.assert_array_equal(m_moved, m)
    assert np.isinf(margin.evaluate_np(moved)).all()  # the world-frame state is outside the support
