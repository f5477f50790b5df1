"""Statistical margins where they are used (issue 15): joint coverage over k and groups checked against an
independent integrator on hidden states, a shrunk quantile caught, level 0.999 (finite with enough
calibration windows, +inf and a log line naming the key without), adaptive conformal (ACI) update rules,
its feedback from the filter's past predictions, and the closed-loop calibration's extra windows."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from _helpers import dop853_backup

from kcbf.backup.quadrotor import HoverPD
from kcbf.bounds.adaptive import AdaptiveConformal, aci_update
from kcbf.bounds.conformal import (
    ConformalMargin,
    calibrate_conformal,
    conformal_rank_quantile,
    min_calibration_windows,
)
from kcbf.data.landing import rollout_np
from kcbf.pipeline.coverage import coverage_along
from kcbf.safety.adaptive import ConformalFeedback, check_adaptive
from kcbf.systems.quadrotor import Quadrotor

GROUPS = {
    "xy": [0, 1],
    "z_below": {"components": [2], "side": "below"},
    "z_above": {"components": [2], "side": "above"},
}
K, TS, TS_INNER = 20, 0.01, 1e-3


def _near_ground_states(rng, B):
    """Slow, nearly level quadrotors at 5-40 cm, where the ground effect the predictor ignores acts."""
    X = np.zeros((B, 16))
    X[:, 0:2] = rng.uniform(-0.05, 0.05, (B, 2))
    X[:, 2] = rng.uniform(0.05, 0.4, B)
    X[:, 3:6] = rng.uniform(-0.05, 0.05, (B, 3))
    X[:, 6:9] = rng.uniform(-0.3, 0.3, (B, 3))
    X[:, 9:12] = rng.uniform(-0.2, 0.2, (B, 3))
    X[:, 12:16] = 497.61 * rng.uniform(0.9, 1.05, (B, 4))
    return X


def _calibrated():
    """Margins at level 0.9 for the no-ground-effect simulator as predictor of the ground-effect world,
    calibrated on the world simulator's windows; hidden states with their DOP853 truth."""
    world, nominal = Quadrotor(ground_effect=True), Quadrotor(ground_effect=False)
    backup = HoverPD(Quadrotor())

    def predict(x0):
        return rollout_np(nominal, backup, x0, TS_INNER, TS, K + 1)

    rng = np.random.default_rng(0)
    Xc = _near_ground_states(rng, 1600)
    wins = rollout_np(world, backup, Xc, TS_INNER, TS, K + 1)
    regions = [{"name": "low", "box": {2: [0.0, 0.2]}}, {"name": "rest", "box": {}}]
    m = calibrate_conformal(predict, wins, np.arange(Xc.shape[0]), GROUPS, regions, level=0.9,
                            norm_quantile=0.9, floor=1e-5, seed=0)
    Xh = _near_ground_states(np.random.default_rng(1), 500)
    return m, Xh, predict(Xh), dop853_backup(world, backup, Xh, K, TS, TS_INNER), wins, Xc, predict


@pytest.fixture(scope="module")
def calibrated():
    return _calibrated()


def test_simulator_windows_are_the_independent_integrators(calibrated):
    """The windows the margins were calibrated on come from the simulator; the hidden truth from DOP853:
    they agree to far below the margins."""
    world, backup = Quadrotor(ground_effect=True), HoverPD(Quadrotor())
    m, Xh, pred, true, *_ = calibrated
    sim = rollout_np(world, backup, Xh[:50], TS_INNER, TS, K + 1)
    assert np.abs(sim[..., :3] - true[:50, :, :3]).max() < 1e-7
    assert m.margins[np.isfinite(m.margins)].min() >= 1e-5


def test_joint_coverage_on_hidden_states_meets_the_level(calibrated):
    m, Xh, pred, true, *_ = calibrated
    c = coverage_along(m, pred, true, m.evaluate_np(Xh))
    assert c["finite"] == Xh.shape[0]  # every hidden state is in a calibrated region
    sd = math.sqrt(0.9 * 0.1 / c["finite"])
    assert c["coverage"] >= 0.9 - 3 * sd, c["coverage"]
    assert c["coverage"] <= 0.99  # and not trivially wide
    # the errors the margins cover are real: the predictor misses the ground effect
    assert np.abs(pred[:, -1, 2] - true[:, -1, 2]).max() > 1e-3


def test_a_shrunk_quantile_loses_the_level(calibrated):
    """Margins x 0.8 on the same hidden states fall below the level: the coverage check can fail."""
    m, Xh, pred, true, *_ = calibrated
    c = coverage_along(m, pred, true, 0.8 * m.evaluate_np(Xh))
    assert c["coverage"] < 0.9 - 3 * math.sqrt(0.09 / c["finite"]), c["coverage"]


def test_covered_is_joint_over_k_and_groups():
    m = ConformalMargin(GROUPS, [{"name": "all", "box": {}}], np.ones((1, 3, 3)), [1.0], [10], 0.9)
    pred = np.zeros((3, 3, 3))
    true = np.zeros((3, 3, 3))
    true[1, 2, 0] = 1.5  # one k of group xy out
    true[2, 1, 2] = -1.5  # truth below the prediction: z_below out at one k
    assert m.covered(pred, true, np.ones((3, 3, 3))).tolist() == [True, False, False]
    true[2, 1, 2] = +1.5  # above, but z_above covers it... not at 1.5 > 1
    assert m.covered(pred, true, np.ones((3, 3, 3))).tolist() == [True, False, False]
    wide = np.ones((3, 3, 3))
    wide[..., 2] = 2.0
    assert m.covered(pred, true, wide).tolist() == [True, False, True]


def test_coverage_along_forgives_rounding_only():
    """A radius of 0 (the sound bound at k = 0) against an error of 1e-16 m is rounding, not a miss; 1e-9 m
    beyond the radius is a miss."""
    m = ConformalMargin(GROUPS, [{"name": "all", "box": {}}], np.ones((1, 3, 3)), [1.0], [10], 0.9)
    pred, true = np.zeros((3, 3, 3)), np.zeros((3, 3, 3))
    radii = np.full((3, 3, 3), 0.5)
    radii[:, 0] = 0.0
    true[0, 0, 2] = -1e-16  # below by rounding at k = 0
    true[1, 0, 2] = -1e-9   # below by a nanometre at k = 0
    true[2, 2, 0] = 0.5 + 1e-9  # xy beyond its radius at k = 2
    c = coverage_along(m, pred, true, radii)
    assert c["covered_mask"].tolist() == [True, False, False] and c["coverage"] == pytest.approx(1 / 3)
    assert coverage_along(m, pred, true, radii, tol=0.0)["covered_mask"].tolist() == [False, False, False]


# ---------------------------------------------------------------------------------------- level 0.999
def _windows(rng, M):
    x0 = rng.uniform(0, 1, (M, 3))
    truth = np.repeat(x0[:, None], 6, axis=1) + 1e-3 * rng.standard_normal((M, 6, 3))
    truth[:, 0] = x0
    return x0, truth


def _zero_predict(x0):
    return np.repeat(x0[:, None], 6, axis=1)


def test_min_calibration_windows_and_the_rank():
    assert [min_calibration_windows(lv) for lv in (0.9, 0.95, 0.99, 0.999)] == [9, 19, 99, 999]
    for lv in (0.9, 0.95, 0.99, 0.999):
        n = min_calibration_windows(lv)
        s = np.arange(1.0, n + 1)
        assert math.isfinite(conformal_rank_quantile(s, lv))
        assert math.isinf(conformal_rank_quantile(s[:-1], lv))
    assert conformal_rank_quantile(np.arange(1.0, 100.0), 0.5) == 50.0
    with pytest.raises(ValueError, match="margin.level"):
        min_calibration_windows(1.0)


def test_level_0999_is_finite_with_enough_windows_and_inf_without(caplog):
    rng = np.random.default_rng(5)
    regions = [{"name": "all", "box": {}}]
    x0, truth = _windows(rng, 2000)  # half of them (1000 >= 999) decide q
    m = calibrate_conformal(_zero_predict, truth, np.arange(2000), GROUPS, regions, level=0.999)
    assert m.n_cal[0] == 1000 and np.isfinite(m.q).all() and np.isfinite(m.margins).all()
    # q is the largest but one of the 1000 scores: ceil(1001 * 0.999) = 1000
    assert m.q[0] == pytest.approx(np.sort(m.scores[0])[999])
    with caplog.at_level(logging.WARNING, logger="kcbf.bounds.conformal"):
        few = calibrate_conformal(_zero_predict, truth[:1900], np.arange(1900), GROUPS, regions, level=0.999)
    assert np.isinf(few.q).all() and np.isinf(few.evaluate_np(x0[:5])).all()
    assert "margin.calibration_scale" in caplog.text and ">= 999" in caplog.text
    # fresh windows: the 0.999 margins cover them (joint over k and groups)
    x1, t1 = _windows(rng, 3000)
    cov = m.covered(_zero_predict(x1), t1, m.evaluate_np(x1)).mean()
    assert cov >= 0.999 - 3 * math.sqrt(0.999 * 0.001 / 3000)


def test_scores_survive_the_state_round_trip_and_re_rank():
    rng = np.random.default_rng(6)
    x0, truth = _windows(rng, 400)
    m = calibrate_conformal(_zero_predict, truth, np.arange(400), GROUPS, [{"name": "all", "box": {}}],
                            level=0.9)
    m2 = ConformalMargin.from_state(m.state())
    np.testing.assert_array_equal(m2.scores[0], m.scores[0])
    assert m2.quantile_at(0.9)[0] == m.q[0]  # re-ranking at the calibration level gives q back
    assert m2.quantile_at(0.95)[0] > m.q[0] and np.isinf(m2.quantile_at(0.999)[0])
    assert m2.quantile_at(-0.1)[0] == 0.0
    old = m.state()
    old.pop("scores")  # a checkpoint from before the scores were kept
    with pytest.raises(ValueError, match="filter.adaptive"):
        AdaptiveConformal(ConformalMargin.from_state(old))


# ---------------------------------------------------------------------------------------- ACI
def _margin_with_scores(scores, level=0.9):
    s = np.asarray(scores, dtype=np.float64)
    q = conformal_rank_quantile(s, level)
    return ConformalMargin({"e": [0]}, [{"name": "all", "box": {}}], np.ones((1, 1, 2)), [q], [s.size],
                           level, scores=[s])


def test_aci_update_rule():
    assert aci_update(0.1, 0.1, 0.01, True) == pytest.approx(0.1 - 0.01 * 0.9)
    assert aci_update(0.1, 0.1, 0.01, False) == pytest.approx(0.1 + 0.01 * 0.1)
    aci = AdaptiveConformal(_margin_with_scores(np.arange(1.0, 100.0)), gamma=0.05)
    assert aci.alpha == pytest.approx(0.1) and aci.factor(np.array([0]))[0] == pytest.approx(1.0)
    aci.update(True)  # a miss: a higher level, wider margins
    assert aci.alpha_t == pytest.approx(0.1 - 0.05 * 0.9) and aci.factor(np.array([0]))[0] > 1.0
    for _ in range(3):
        aci.update(True)
    assert aci.alpha_t < 0 and np.isinf(aci.factor(np.array([0]))[0])  # more than the scores can give
    assert aci.factor(np.array([-1]))[0] == 1.0  # no region: the margins stay +inf anyway
    for _ in range(400):
        aci.update(False)
    assert aci.alpha_t > 1 and aci.factor(np.array([0]))[0] == 0.0
    assert aci.summary()["feedback_rounds"] == 404
    with pytest.raises(ValueError, match="gamma"):
        AdaptiveConformal(_margin_with_scores(np.arange(1.0, 100.0)), gamma=0.0)


def test_aci_holds_the_long_run_level_under_a_shift_where_static_margins_do_not():
    """Calibrated on N(0, 1) scores, tested on scores 1.5x larger: static margins miss ~3x alpha; ACI's
    miss rate over T rounds is within (max(alpha, 1 - alpha) + gamma) / (gamma T) of alpha."""
    rng = np.random.default_rng(7)
    alpha, gamma, T = 0.05, 0.02, 4000
    m = _margin_with_scores(np.abs(rng.standard_normal(2000)), level=1 - alpha)
    aci = AdaptiveConformal(m, gamma=gamma)
    static_miss = aci_miss = 0
    for _ in range(T):
        s = 1.5 * abs(rng.standard_normal())
        static_miss += s > m.q[0]
        aci.update(bool(s > m.q[0] * aci.factor(np.array([0]))[0]))
    aci_miss = aci.misses
    assert static_miss / T > 2 * alpha
    assert abs(aci_miss / T - alpha) <= (max(alpha, 1 - alpha) + gamma) / (gamma * T) + 1e-12


def test_feedback_from_backup_windows():
    """Source backup: a window opened at a fallback is a miss as soon as the measured position leaves its
    margin, covered after K samples of backup, and gives nothing when the backup is interrupted."""
    m = ConformalMargin(GROUPS, [{"name": "all", "box": {}}], np.full((1, 3, 3), 0.1), [1.0], [99], 0.9,
                        scores=[np.linspace(0.5, 1.5, 99)])
    aci = AdaptiveConformal(m, gamma=0.01)
    fb = ConformalFeedback(aci, [0, 1, 2], K=2, Ts=0.01, control_period=0.005, source="backup")
    X = np.zeros((1, 16))
    P = np.zeros((1, 3, 3))  # predicted at rest
    radii = {g: np.full((1, 3), 0.1) for g in GROUPS}

    def call(x, fallback):
        fb.observe(x)
        fb.record(np.array([0]), x, P, radii, np.array([True]), np.array([fallback]))

    for _ in range(5):  # t = 0..4, a window opened at each; at rest as predicted
        call(X, True)
    assert aci.rounds == 1 and aci.misses == 0  # t = 0's window reached k = K = 2 (4 calls) covered
    X2 = X.copy()
    X2[0, 2] = -0.5  # 0.5 m below every prediction
    fb.observe(X2)  # t = 5: the windows of t = 1 (k = 2) and t = 3 (k = 1) miss; t = 2, 4 are between samples
    assert aci.rounds == 3 and aci.misses == 2
    # interrupted: no round
    fb2 = ConformalFeedback(AdaptiveConformal(m, gamma=0.01), [0, 1, 2], 2, 0.01, 0.005, source="backup")
    fb2.observe(X)
    fb2.record(np.array([0]), X, P, radii, np.array([True]), np.array([True]))
    fb2.observe(X)
    fb2.record(np.array([0]), X, P, radii, np.array([True]), np.array([False]))
    for _ in range(6):
        fb2.observe(X2)
        fb2.record(np.array([0]), X, P, radii, np.array([True]), np.array([False]))
    assert fb2.aci.rounds == 0


def test_feedback_from_the_simulator_waits_for_the_window():
    m = ConformalMargin(GROUPS, [{"name": "all", "box": {}}], np.full((1, 3, 3), 0.1), [1.0], [99], 0.9,
                        scores=[np.linspace(0.5, 1.5, 99)])
    aci = AdaptiveConformal(m, gamma=0.01)

    def truth(x0):  # the truth falls 1 m below every prediction at k = 2
        out = np.repeat(x0[:, None], 3, axis=1)
        out[:, 2, 2] -= 1.0
        return out

    fb = ConformalFeedback(aci, [0, 1, 2], K=2, Ts=0.01, control_period=0.005, source="simulator",
                           truth=truth, batch=1)
    X = np.zeros((1, 16))
    P = np.zeros((1, 3, 3))
    radii = {g: np.full((1, 3), 0.1) for g in GROUPS}
    for t in range(6):
        fb.observe(X)
        assert aci.rounds == max(0, t - 3)  # window s is due at s + K Ts / dt = s + 4
        fb.record(np.array([0]), X, P, radii, np.array([True]), np.array([False]))
    assert aci.misses == aci.rounds == 2
    # margins ACI made +inf (alpha_t < 0) cover whatever happens: covered rounds, so alpha_t rises again
    inf = {g: np.full((1, 3), np.inf) for g in GROUPS}
    for _ in range(6):
        fb.observe(X)
        fb.record(np.array([0]), X, P, inf, np.array([True]), np.array([False]))
    assert aci.misses == 6 and aci.rounds == 8  # t = 2..5 missed (finite radii), t = 6, 7 covered
    with pytest.raises(ValueError, match="simulator"):
        ConformalFeedback(aci, [0, 1, 2], 2, 0.01, 0.005, source="simulator")
    with pytest.raises(ValueError, match="whole number"):
        ConformalFeedback(aci, [0, 1, 2], 2, 0.01, 0.003)


def test_check_adaptive_options():
    assert check_adaptive(None) is None and check_adaptive({"enabled": False}) is None
    opts = check_adaptive({"enabled": True, "gamma": 0.01, "source": "simulator"})
    assert opts["gamma"] == 0.01 and opts["source"] == "simulator" and opts["alpha"] is None
    with pytest.raises(ValueError, match="unknown keys"):
        check_adaptive({"enabled": True, "gama": 0.01})
    with pytest.raises(ValueError, match="filter.adaptive.gamma"):
        check_adaptive({"enabled": True, "gamma": -1})


# ---------------------------------------------------------------------------------------- calibration data
class _StayModel:
    """A 'model' predicting that the state stays put."""

    def __init__(self, K):
        self.K = K

    def predict_np(self, x):
        return np.repeat(x[:, None], self.K + 1, axis=1), None


def _cal_setup(preselect: bool):
    from types import SimpleNamespace

    from omegaconf import OmegaConf

    from kcbf.backup.base import BackupPolicy
    from kcbf.data.dataset import TrajectoryDataset

    K = 3
    rng = np.random.default_rng(8)
    x = np.cumsum(1e-3 * rng.standard_normal((300, 12, 3)), axis=1) + rng.uniform(0, 1, (300, 1, 3))
    lengths = np.full(300, 12)
    lengths[:5] = 6  # short ones: only their first 3 starts have a recorded K-step future
    x[:5, 6:] = np.nan
    cal = TrajectoryDataset(x, lengths, 0.01)
    cfg = OmegaConf.create({"seed": 0, "margin": {
        "groups": {"xy": [0, 1], "z": [2]}, "regions": [{"name": "low", "box": {"2": [0.0, 0.5]}},
                                                {"name": "rest", "box": {}}],
        "level": 0.9, "norm_quantile": 0.9, "preselect": preselect}})
    backup = SimpleNamespace(snap=lambda x, ts: x, closed_loop=lambda x: x * 0 + 1)
    assert not isinstance(backup, BackupPolicy)
    return cfg, SimpleNamespace(K=K, model=_StayModel(K), backup=backup, ts=0.01), cal


def test_preselected_windows_are_one_per_trajectory_and_region():
    from kcbf.pipeline.fit import _preselected_windows

    cfg, ctrl, cal = _cal_setup(True)
    wins, traj = _preselected_windows(cfg, ctrl, cal)
    assert wins.shape[1:] == (4, 3) and np.isfinite(wins).all()
    reg = np.where((wins[:, 0, 2] >= 0) & (wins[:, 0, 2] <= 0.5), 0, 1)
    pairs = set(zip(traj.tolist(), reg.tolist(), strict=True))
    assert len(pairs) == traj.size  # never two windows of one trajectory in one region
    for w, t in zip(wins[:20], traj[:20], strict=True):  # each is a real window of its trajectory
        j = int(np.flatnonzero(np.all(cal.x[t, :, :] == w[0], axis=1))[0])
        np.testing.assert_array_equal(w, cal.x[t, j : j + 4])


def test_closed_loop_windows_extend_or_replace_the_calibration():
    from kcbf.pipeline.fit import calibrate_margins

    cfg, ctrl, cal = _cal_setup(True)
    base = calibrate_margins(cfg, ctrl, cal)
    rng = np.random.default_rng(9)
    x0 = rng.uniform(0, 0.4, (400, 3))  # closed-loop windows, all in region "low", with 10x the errors
    extra = np.repeat(x0[:, None], 4, axis=1) + 1e-2 * rng.standard_normal((400, 4, 3))
    extra[:, 0] = x0
    added = calibrate_margins(cfg, ctrl, cal, extra=(extra, np.arange(400)))
    only = calibrate_margins(cfg, ctrl, cal, extra=(extra, np.arange(400)), replace=True)
    assert added.n_cal[0] > base.n_cal[0] and added.n_cal[1] == base.n_cal[1]
    assert only.n_cal[1] == 0 and only.n_cal[0] == 200
    assert added.margins[0, 0, -1] > 3 * base.margins[0, 0, -1]  # the harder windows widen the margins
    per_episode = calibrate_margins(cfg, ctrl, cal, extra=(extra, np.arange(400) // 40), replace=True)
    assert per_episode.n_cal[0] == 5  # one window per episode and region: 10 episodes, half decide q
    without_data = calibrate_margins(cfg, ctrl, None, extra=(extra, np.arange(400)), replace=True)
    np.testing.assert_array_equal(without_data.margins, only.margins)  # replace reads no calibration data
    with pytest.raises(ValueError, match="replace=True needs the extra windows"):
        calibrate_margins(cfg, ctrl, cal, replace=True)


# ---------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_closed_loop_calibration_and_adaptive_filter_end_to_end_small(tmp_path):
    """~40 s: train a tiny landing controller with margin.closed_loop (2 filtered episodes), then scenario 3
    with filter.adaptive (simulator feedback): the extra windows reach the calibration, ACI gets rounds, and
    the coverage along the run is measured on the margins the filter used."""
    from kcbf import pipeline
    from kcbf.config import load_config
    from kcbf.export import load_controller
    from kcbf.pipeline.coverage import RecordingFilter, backup_truth

    ov = ["progress=false", "logger=none", "experiment=quadrotor_landing", "horizon=20", "data.n_samples=31",
          "data.n_trajectories=160", "data.collector.n_runs=30", "data.collector.descent.run_time=1.5",
          "bound.max_anchors=800", "bound.first_order.anchors=60", "scenario.descent_states=50",
          "scenario.duration=0.3", "edmd.max_spectral_radius=null", "margin.closed_loop.episodes=2",
          "margin.closed_loop.states_per_episode=50"]
    m = pipeline.train(load_config(ov), tmp_path / "train")
    assert m["margin_closed_loop"]["episodes"] == 2 and m["margin_closed_loop"]["windows"] == 100
    ctrl = load_controller(tmp_path / "train" / "controller.pt", system="quadrotor")
    assert ctrl.margin.scores is not None
    cfg = load_config([*ov, "filter.adaptive.enabled=true", "filter.adaptive.source=simulator",
                       "filter.adaptive.batch=8"])
    world, backup = pipeline.make_world(cfg)
    sc = pipeline.make_scenario(cfg)
    filt = RecordingFilter(sc.build_filter(ctrl, world, cfg.filter, 3))
    ep = sc.run(ctrl, world, filt, 3)
    assert ep.metrics["adaptive_source"] == "simulator" and ep.metrics["adaptive_feedback_rounds"] > 0
    assert ep.metrics["adaptive_horizon_calls"] == 40  # K Ts / dt = 20 x 0.01 / 0.005
    X, radii, _ = filt.recorded()
    true = backup_truth(world, backup, X, ctrl.ts, ctrl.Ts, ctrl.K)
    c = coverage_along(ctrl.margin, ctrl.model.predict_np(X)[0], true, radii)
    assert c["states"] == X.shape[0] > 0 and 0.0 <= c["coverage"] <= 1.0
    with pytest.raises(ValueError, match="filter.adaptive"):
        sc.build_filter(ctrl, world, load_config([*ov, "filter.adaptive.enabled=true",
                                                  "filter.certificate=none"]).filter, 3)


def test_closed_loop_windows_can_draw_from_the_certified_steps_only(monkeypatch):
    """margin.closed_loop.certified_only: the windows start only at airborne agent-steps where the filter
    certified an input (no fallback); an episode set with none is an error naming the key."""
    import types

    from kcbf.config import load_config
    from kcbf.pipeline import coverage, scenarios

    T, N, n = 30, 3, 16
    rng = np.random.default_rng(4)
    x = rng.standard_normal((T + 1, N, n))
    active = rng.random((T, N)) < 0.8
    fallback = rng.random((T, N)) < 0.6

    class FakeScenario:
        starts = [[0.0, 0.0, 1.0]] * N

        def build_filter(self, *a):
            return None

        def run(self, *a, **k):
            return types.SimpleNamespace(arrays={"x": x, "active": active, "fallback": fallback,
                                                 "landed": np.zeros(N, bool)})

    monkeypatch.setattr(scenarios, "make_scenario", lambda cfg: FakeScenario())
    monkeypatch.setattr(coverage, "backup_truth", lambda world, backup, X0, *a, **k: X0[:, None])
    cfg = load_config(["experiment=quadrotor_landing", "progress=false"])
    ctrl = types.SimpleNamespace(backup=None, ts=0.001, Ts=0.01, K=1)
    certified = x[:-1][active & ~fallback]
    for only, pool in ((False, x[:-1][active]), (True, certified)):
        wins, ep, info = coverage.closed_loop_windows(cfg, ctrl, None, 2, 0, 1000, certified_only=only)
        assert wins.shape[0] == 2 * pool.shape[0] and info["states_drawn_from"] == 2 * pool.shape[0]
        assert info["states_visited"] == 2 * int(active.sum()) and info["certified_only"] is only
        drawn = {r.tobytes() for r in wins[:, 0]}
        assert drawn == {r.tobytes() for r in pool}  # every state of the pool, nothing else
    fallback[:] = True
    with pytest.raises(ValueError, match="margin.closed_loop.*certified no step"):
        coverage.closed_loop_windows(cfg, ctrl, None, 2, 0, 10, certified_only=True)


def test_closed_loop_passes_run_each_under_the_last_passes_margins(monkeypatch):
    """margin.closed_loop.passes: every pass runs new episodes (another seed) under the margins the pass
    before gave, and calibrates on its own windows; passes < 1 is an error naming the key."""
    import types

    from kcbf.config import load_config
    from kcbf.pipeline import coverage, training

    seen = []

    def fake_windows(cfg, ctrl, world, episodes, seed, states_per_episode, **kw):
        seen.append((seed, ctrl.margin))
        return np.zeros((3, 2, 1)), np.arange(3), {"episodes": episodes, "states_visited": 9, "windows": 3,
                                                   "landed": 0}

    made = []

    def fake_calibrate(cfg, ctrl, cal, extra=None, replace=False):
        made.append(types.SimpleNamespace(q=np.array([len(made) + 1.0, np.inf]), replace=replace))
        return made[-1]

    monkeypatch.setattr(coverage, "closed_loop_windows", fake_windows)
    monkeypatch.setattr(training, "calibrate_margins", fake_calibrate)
    cfg = load_config(["experiment=quadrotor_landing", "margin.closed_loop.episodes=4",
                       "margin.closed_loop.passes=3", "margin.closed_loop.replace=true", "progress=false"])
    ctrl = types.SimpleNamespace(margin="first calibration")
    info = training._closed_loop_recalibration(cfg, ctrl, None, None)
    assert [m for _, m in seen] == ["first calibration", made[0], made[1]]
    assert len({s for s, _ in seen}) == 3 and ctrl.margin is made[2] and all(m.replace for m in made)
    assert info["passes"] == 3 and info["q_per_pass"] == [[1.0, np.inf], [2.0, np.inf], [3.0, np.inf]]
    cfg.margin.closed_loop.passes = 0
    with pytest.raises(ValueError, match="margin.closed_loop.passes"):
        training._closed_loop_recalibration(cfg, ctrl, None, None)
