"""What the method side asks of systems and backups (issue 14): the ground barrier `GroundParaboloid` against
closed forms, finite differences and a dense sampling of its uncertainty set; the backup capabilities
(`flow_sensitivity_np`, `continuous_flow_sensitivity_np`, `input_patterns`) and what uses them refusing a
backup without them, naming the key; `Quadrotor.xdot_np`; `frame_model` and the frame indices a checkpoint
stores (`frame_spec`). float64, explicit tolerances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _helpers import quad_starts

from kcbf.backup.base import BackupPolicy
from kcbf.backup.quadrotor import MOTOR_MIX, HoverPD
from kcbf.backup.quadrotor_flow import continuous_flow_sensitivity
from kcbf.bounds.build import first_order_terms
from kcbf.bounds.flow_gain import estimate_flow_gain
from kcbf.koopman.frame import YawFrameModel, frame_model
from kcbf.safety.barriers import GroundParaboloid
from kcbf.safety.landing import RADII, LandingCBFFilter, NominalFlowPredictor
from kcbf.systems import DubinsCar, Quadrotor
from kcbf.systems.quadrotor_np import rates_np

TS, TS_INNER = 0.01, 1e-3


# ------------------------------------------------------------------------------------------ ground barrier
@pytest.fixture(scope="module")
def ground():
    return GroundParaboloid(0.04, 5.0)


def _positions(rng, shape, r=0.3):
    p = np.empty((*shape, 3))
    p[..., :2] = rng.uniform(-r, r, (*shape, 2))
    p[..., 2] = rng.uniform(0.0, 1.0, shape)
    return p


def test_ground_barrier_closed_forms(ground):
    """h = z - z0 - c (x^2 + y^2), `radial` of (z, ||(x, y)||) the same, `robust_h` with zero radii h, all
    batched over leading axes and along any coordinate axis."""
    rng = np.random.default_rng(0)
    p = _positions(rng, (4, 7))
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    closed = z - 0.04 - 5.0 * (x * x + y * y)
    h = ground.h(p)
    assert h.shape == (4, 7)
    np.testing.assert_allclose(h, closed, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ground.radial(z, np.hypot(x, y)), closed, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ground.robust_h(p), closed, rtol=0, atol=1e-15)
    pt = np.moveaxis(p, -1, 1)  # (4, 3, 7)
    np.testing.assert_array_equal(ground.h(pt, axis=1), h)
    np.testing.assert_array_equal(ground.robust_h(pt, axis=-2), ground.robust_h(p))
    # the robust value in closed form
    rz, rxy = rng.uniform(0, 0.02, (4, 7)), rng.uniform(0, 0.05, (4, 7))
    np.testing.assert_allclose(ground.robust_h(p, rz, rxy),
                               (z - rz) - 0.04 - 5.0 * (np.hypot(x, y) + rxy) ** 2, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="3 coordinates"):
        ground.h(p[..., :2])


def test_robust_ground_barrier_is_the_exact_worst_case(ground):
    """robust_h(p_hat, rz, rxy) = min of h over z in [z_hat - rz, z_hat + 0.02] and (x, y) in the disc of
    radius rxy: never above the sampled minimum, and within the grid's resolution of it (1e-6 with 1441
    angles on the boundary and 21 radii inside). Also at the pad centre (r = 0), where every boundary point is
    worst."""
    rng = np.random.default_rng(1)
    p = _positions(rng, (6,))
    p[0, :2] = 0.0
    rz, rxy = rng.uniform(0, 0.02, 6), rng.uniform(0.001, 0.05, 6)
    robust = ground.robust_h(p, rz, rxy)
    ang = np.linspace(0, 2 * np.pi, 1441)
    rad = np.linspace(0, 1, 21)
    for i in range(6):
        dz = np.linspace(-rz[i], 0.02, 9)
        d = rxy[i] * (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[None])  # (21, 1441, 2)
        q = np.empty((dz.size, *d.shape[:2], 3))
        q[..., :2] = p[i, :2] + d[None]
        q[..., 2] = p[i, 2] + dz[:, None, None]
        sampled = ground.h(q).min()
        assert robust[i] <= sampled + 1e-15
        assert robust[i] == pytest.approx(sampled, abs=1e-6)
    assert robust[0] == pytest.approx(p[0, 2] - rz[0] - 0.04 - 5.0 * rxy[0] ** 2, abs=1e-15)


@pytest.mark.parametrize("with_radius", [False, True], ids=["nominal", "robust"])
def test_ground_barrier_gradient_matches_central_differences(ground, with_radius):
    """grad (batched, (B, K, 3), and along axis -2, (B, 3, K)) == central differences of robust_h in p
    (h = 1e-6), away from the pad centre; at the centre the horizontal part is 0."""
    rng = np.random.default_rng(2)
    p = _positions(rng, (3, 5))
    rxy = rng.uniform(0, 0.05, (3, 5)) if with_radius else 0.0
    rz = 0.01
    g = ground.grad(p, rxy)
    assert g.shape == (3, 5, 3)
    fd = np.empty_like(g)
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-6
        fd[..., j] = (ground.robust_h(p + e, rz, rxy) - ground.robust_h(p - e, rz, rxy)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-7, atol=1e-8)
    np.testing.assert_array_equal(np.moveaxis(ground.grad(np.moveaxis(p, -1, 1), rxy, axis=-2), 1, -1), g)
    if not with_radius:
        np.testing.assert_allclose(g[..., :2], -2 * 5.0 * p[..., :2], rtol=1e-13, atol=1e-15)
    centre = np.array([[0.0, 0.0, 0.3]])
    np.testing.assert_array_equal(ground.grad(centre, np.array([0.02])), [[0.0, 0.0, 1.0]])


def test_ground_parameters_are_required_and_checked_naming_the_key():
    g = GroundParaboloid.from_config({"z0": 0.04, "curvature": 5})
    assert g == GroundParaboloid(0.04, 5.0) and isinstance(g.curvature, float)
    assert GroundParaboloid.from_config(None) is None and GroundParaboloid.from_config(g) is g
    for bad, key in (({"curvature": 5.0}, r"scenario\.ground\.z0"),
                     ({"z0": 0.04}, r"scenario\.ground\.curvature"),
                     ({"z0": float("nan"), "curvature": 5.0}, r"scenario\.ground\.z0"),
                     ({"z0": 0.04, "curvature": -1.0}, r"scenario\.ground\.curvature"),
                     ({"z0": 0.04, "curvature": "5"}, r"scenario\.ground\.curvature"),
                     ({"z0": 0.04, "curvature": 5.0, "radius": 1.0}, r"scenario\.ground: unknown keys"),
                     ([0.04, 5.0], r"scenario\.ground: must be a mapping")):
        with pytest.raises(ValueError, match=key):
            GroundParaboloid.from_config(bad)
    with pytest.raises(ValueError, match=r"scenario\.ground\.z0"):
        GroundParaboloid(float("inf"), 5.0)
    with pytest.raises(TypeError):
        GroundParaboloid(0.04)  # no defaults: both are required


class _Predictor:
    """A fixed prediction: hovering agents, zero sensitivity, small radii."""

    K, Ts = 5, TS

    def __call__(self, X):
        N = X.shape[0]
        xs = np.repeat(X[:, None], self.K + 1, axis=1)
        radii = {g: np.full((N, self.K + 1), 0.001) for g in RADII}
        return xs, np.zeros((N, self.K + 1, 16, 16)), radii, np.ones(N, dtype=bool)


def test_landing_filter_takes_a_ground_paraboloid_or_its_mapping():
    q = Quadrotor()
    a = LandingCBFFilter(_Predictor(), q, HoverPD(q), 1, ground=GroundParaboloid(0.04, 5.0))
    b = LandingCBFFilter(_Predictor(), q, HoverPD(q), 1, ground={"z0": 0.04, "curvature": 5.0})
    assert a.ground == b.ground == GroundParaboloid(0.04, 5.0)
    with pytest.raises(ValueError, match=r"scenario\.ground\.curvature"):
        LandingCBFFilter(_Predictor(), q, HoverPD(q), 1, ground={"z0": 0.04})


# ------------------------------------------------------------------------------------------ capabilities
class _NoCapabilities(HoverPD):
    """HoverPD offering none of the optional capabilities (its numpy Jacobian stays)."""

    flow_sensitivity_np = None
    continuous_flow_sensitivity_np = None
    input_patterns = None


class _Counting(HoverPD):
    """HoverPD counting the calls of its flow_sensitivity_np."""

    calls = 0

    def flow_sensitivity_np(self, *args, **kwargs):
        type(self).calls += 1
        return super().flow_sensitivity_np(*args, **kwargs)


def test_base_policy_offers_no_capability():
    for name in ("flow_sensitivity_np", "continuous_flow_sensitivity_np", "input_patterns"):
        assert getattr(BackupPolicy, name) is None
        assert callable(getattr(HoverPD(Quadrotor()), name))


def test_flow_gain_dispatch_on_the_capability():
    """estimate_flow_gain takes the policy's flow_sensitivity_np when it offers it (and keeps the base snap),
    autograd otherwise: the same gains, 1e-10 relative, on a few quadrotor states (one near the ground;
    nominal and with ground effect), K = 2."""
    rng = np.random.default_rng(3)
    states = torch.from_numpy(np.concatenate([quad_starts(rng, 2), quad_starts(rng, 1, z=(0.06, 0.1))]))
    coords, comps = (0, 2, 3, 5, 6, 8, 12), (0, 1, 2)
    for ge in (False, True):
        system = Quadrotor(ground_effect=ge)
        _Counting.calls = 0
        fast = estimate_flow_gain(_Counting(system), states, TS_INNER, TS, 2, coords, comps)
        assert _Counting.calls == 1
        slow = estimate_flow_gain(_NoCapabilities(system), states, TS_INNER, TS, 2, coords, comps)
        assert fast.shape == (3, len(coords)) and fast.dtype == torch.float64
        torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-12)

    class Snapping(_Counting):  # a post-step rule: the capability's plain zero-order hold does not hold
        def snap(self, x, ts):
            return x

    _Counting.calls = 0
    snapped = estimate_flow_gain(Snapping(Quadrotor()), states[:1], TS_INNER, TS, 1, coords, comps)
    assert _Counting.calls == 0 and snapped.shape == (2, len(coords))


def test_first_order_terms_need_the_flow_capability():
    system = Quadrotor()
    sym = system.symmetry("position_xy")
    w = np.zeros((2, 3, 16))
    with pytest.raises(ValueError, match=r"bound\.first_order.*flow_sensitivity_np"):
        first_order_terms(_NoCapabilities(system), w, sym.relative(w), sym, np.ones(14), TS_INNER, TS, 2)


def test_nominal_flow_predictor_uses_the_backup_capability():
    """NominalFlowPredictor == the backup's continuous_flow_sensitivity_np on the given nominal system
    (bit-identical to the function it wraps), radii 0; a backup without it is refused at construction."""
    world, nominal = Quadrotor(ground_effect=True), Quadrotor()
    backup = HoverPD(world)
    x = quad_starts(np.random.default_rng(4), 2)
    pred = NominalFlowPredictor(nominal, backup, 4, TS)
    xs, Q, radii, ok = pred(x)
    X, S = continuous_flow_sensitivity(nominal, backup, x, TS, 4)
    np.testing.assert_array_equal(xs, X)
    np.testing.assert_array_equal(Q, S)
    assert ok.all() and all((radii[g] == 0).all() for g in RADII)
    with pytest.raises(ValueError, match="continuous_flow_sensitivity_np"):
        NominalFlowPredictor(nominal, _NoCapabilities(world), 4, TS)
    with pytest.raises(ValueError, match="continuous_flow_sensitivity_np"):
        NominalFlowPredictor(nominal, object(), 4, TS)


def test_torque_weight_needs_orthonormal_input_patterns():
    """HoverPD's input patterns are the mixer's columns / 2 (orthonormal); torque_weight != 1 with a backup
    offering none, or non-orthonormal ones, is refused naming filter.torque_weight; 1 needs none."""
    q = Quadrotor()
    P = HoverPD(q).input_patterns()
    np.testing.assert_array_equal(P, 0.5 * MOTOR_MIX)
    np.testing.assert_allclose(P.T @ P, np.eye(4), rtol=0, atol=1e-15)
    ground = {"z0": 0.04, "curvature": 5.0}
    with pytest.raises(ValueError, match=r"filter\.torque_weight.*input_patterns"):
        LandingCBFFilter(_Predictor(), q, _NoCapabilities(q), 1, ground=ground, torque_weight=10.0)

    class Skewed(HoverPD):
        def input_patterns(self):
            return MOTOR_MIX  # orthogonal, not normalised

    with pytest.raises(ValueError, match=r"filter\.torque_weight.*orthonormal"):
        LandingCBFFilter(_Predictor(), q, Skewed(q), 1, ground=ground, torque_weight=10.0)
    f = LandingCBFFilter(_Predictor(), q, _NoCapabilities(q), 1, ground=ground)
    x = quad_starts(np.random.default_rng(5), 1, z=(0.5, 0.6))
    U, infos = f(x, np.full((1, 4), 7.6))
    assert U.shape == (1, 4) and np.isfinite(U).all()


def test_quadrotor_xdot_np_is_rates_np():
    """The system contract's xdot_np (the landing filter's drift term) is rates_np exactly, and the torch
    field to rounding."""
    q = Quadrotor(ground_effect=True)  # the nominal field either way
    rng = np.random.default_rng(6)
    x, u = quad_starts(rng, 5), rng.uniform(0.5, 14.8, (5, 4))
    out = q.xdot_np(x, u)
    np.testing.assert_array_equal(out, rates_np(q, x, u))
    ref = q.xdot(torch.from_numpy(x), torch.from_numpy(u)).numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-10)


# ------------------------------------------------------------------------------------------ frames
@pytest.fixture(scope="module")
def small_model():
    """A K = 5 model on the 47 quadrotor functions with a random near-identity A (no fit needed)."""
    from kcbf.dictionaries import quadrotor_dictionary
    from kcbf.koopman import KoopmanModel

    d = quadrotor_dictionary(47)
    A = np.eye(d.D) + 0.003 * np.random.default_rng(7).normal(size=(d.D, d.D))
    return KoopmanModel(d, torch.from_numpy(A), 5)


def test_frame_model_wraps_in_a_declared_frame(small_model):
    q = Quadrotor()
    assert frame_model(small_model, q, "world") is small_model
    y = frame_model(small_model, q, "yaw")
    assert isinstance(y, YawFrameModel)
    assert y.frame_spec() == {"kind": "yaw", "position": [0, 1], "velocity": [6, 7], "yaw": 5}

    class Mirrored(Quadrotor):  # a system declaring other indices gets them
        prediction_frames = {"yaw": {"position": (1, 0), "velocity": (7, 6), "yaw": 5}}

    assert frame_model(small_model, Mirrored(), "yaw").frame_spec()["velocity"] == [7, 6]
    with pytest.raises(ValueError, match=r"predict_frame.*'body'.*world, yaw"):
        frame_model(small_model, q, "body")
    with pytest.raises(ValueError, match=r"predict_frame.*'yaw'.*frames: world$"):
        frame_model(small_model, DubinsCar(), "yaw")
    with pytest.raises(ValueError, match="predict_frame"):
        YawFrameModel(small_model, position=(0, 1), velocity=(1, 7))  # overlapping indices
    with pytest.raises(ValueError, match="predict_frame"):
        YawFrameModel(small_model, yaw=16)


def test_checkpoint_stores_the_frame_indices(small_model, tmp_path):
    """Controller.state() stores koopman.frame and frame_spec; load_controller rebuilds the wrapper with the
    stored indices (predictions bit-identical, and not those of the default indices); a checkpoint without
    frame_spec gets the system's declared yaw frame; a bad frame_spec is refused."""
    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.data.landing import rollout_np
    from kcbf.export import CheckpointError, Controller, load_controller, read_checkpoint, save_checkpoint

    system = Quadrotor()
    backup = HoverPD(system, land_altitude=None)
    rng = np.random.default_rng(8)
    win = rollout_np(system, backup, quad_starts(rng, 4), TS_INNER, TS, 6)
    sym = system.symmetry("translation_xy")
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win),
                       torch.ones(6, len(sym.distance_coords), dtype=torch.float64),
                       torch.zeros(6, dtype=torch.float64), False, backup.certified_region)
    spec = {"kind": "yaw", "position": [1, 0], "velocity": [7, 6], "yaw": 5}
    mirrored = YawFrameModel(small_model, position=(1, 0), velocity=(7, 6), yaw=5)
    ctrl = Controller(system, backup, mirrored, bound, TS, TS_INNER)
    path = ctrl.save(tmp_path / "mirrored.pt")
    kp = read_checkpoint(path)["koopman"]
    assert kp["frame"] == "yaw" and kp["frame_spec"] == spec
    loaded = load_controller(path, system="quadrotor").model
    assert isinstance(loaded, YawFrameModel) and loaded.frame_spec() == spec
    x = quad_starts(rng, 3, psi=0.8)
    np.testing.assert_array_equal(loaded.predict_np(x)[0], mirrored.predict_np(x)[0])
    np.testing.assert_array_equal(loaded.predict_np(x)[1], mirrored.predict_np(x)[1])
    assert not np.array_equal(loaded.predict_np(x)[0], YawFrameModel(small_model).predict_np(x)[0])
    # a world-frame model stores no frame_spec
    assert "frame_spec" not in Controller(system, backup, small_model, bound, TS, TS_INNER).state()["koopman"]
    # an older checkpoint (no frame_spec): the system's declared frame
    state = ctrl.state()
    del state["koopman"]["frame_spec"]
    old = load_controller(save_checkpoint(state, tmp_path / "old.pt")).model
    assert old.frame_spec() == {"kind": "yaw", "position": [0, 1], "velocity": [6, 7], "yaw": 5}
    for bad in ({"kind": "body"}, {"kind": "yaw", "position": [0, 1], "velocity": [6, 7], "yaw": 99}):
        state["koopman"]["frame_spec"] = bad
        with pytest.raises(CheckpointError, match="frame"):
            load_controller(save_checkpoint(state, tmp_path / "bad.pt"))
