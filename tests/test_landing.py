"""Landing experiment pieces (issue 7): symmetry with an invariant altitude, spectrum capping, split-conformal
margins, the landing filter's robust rows (exact worst cases, gradients by finite differences), its
fallbacks, the acceleration bound behind the ground inter-sample margin, and the episode metrics."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch
from _helpers import REPO, dop853_backup, quad_starts

from kcbf.backup.base import rollout
from kcbf.backup.quadrotor import HoverPD
from kcbf.bounds.conformal import ConformalMargin, calibrate_conformal, group_error
from kcbf.koopman.edmd import cap_spectrum
from kcbf.legacy import LandingPD
from kcbf.safety.landing import RADII, LandingCBFFilter
from kcbf.sim.landing import hover_starts, landing_metrics, run_landing_episode
from kcbf.systems.quadrotor import Quadrotor


@pytest.fixture(scope="module")
def world():
    return Quadrotor(ground_effect=True)


def _states(rng, B, z=(0.1, 1.5)):
    return quad_starts(rng, B, z, psi=None, rates=0.2, rotors=(460.0, 540.0))


# ---------------------------------------------------------------------------------------- symmetry, EDMD
def test_position_xy_symmetry_carries_the_ground_effect_flow(world):
    """Phi(x + (dx, dy, 0...)) = Phi(x) + (dx, dy, 0): the altitude is invariant under horizontal shifts."""
    sym = world.symmetry("position_xy")
    assert sym.components == (0, 1, 2) and 0 not in sym.distance_coords and 2 in sym.distance_coords
    rng = np.random.default_rng(0)
    x0 = _states(rng, 3, z=(0.06, 0.4))
    x1 = x0.copy()
    x1[:, :2] += rng.uniform(-1, 1, (3, 2))
    backup = HoverPD(world, land_altitude=None)
    with torch.no_grad():
        t0 = rollout(world, backup, torch.from_numpy(x0), 1e-3, 0.01, 21).numpy()
        t1 = rollout(world, backup, torch.from_numpy(x1), 1e-3, 0.01, 21).numpy()
    carried = sym.apply(x1, sym.relative(t0)[:, None])[:, 0]
    np.testing.assert_allclose(carried, t1[..., :3], atol=1e-9)


def test_cap_spectrum_moves_only_the_large_eigenvalues():
    rng = np.random.default_rng(1)
    D = 6
    V = rng.normal(size=(D, D))
    lam = np.array([1.0, 1.7, 0.5, 0.9, -1.3, 0.2])
    A = V @ np.diag(lam) @ np.linalg.inv(V)
    A2, moved = cap_spectrum(A, 0.99)
    assert moved == 2
    ev = np.sort(np.abs(np.linalg.eigvals(A2)))
    np.testing.assert_allclose(ev, np.sort([1.0, 0.99, 0.5, 0.9, 0.99, 0.2]), atol=1e-9)
    A3, moved3 = cap_spectrum(A2, 1.0)
    assert moved3 == 0 and np.allclose(A3, A2)
    with pytest.raises(ValueError, match="spectral_cap"):
        cap_spectrum(A, -1.0)


# ---------------------------------------------------------------------------------------- conformal
GROUPS = {
    "xy": [0, 1],
    "z_below": {"components": [2], "side": "below"},
    "z_above": {"components": [2], "side": "above"},
}
REGIONS = [{"name": "low", "box": {2: [0.0, 0.5]}}, {"name": "rest", "box": {}}]


def _synthetic(rng, M, K=10, bias=0.0):
    """Windows whose truth is the 'prediction' (x0 repeated) plus noise growing with k."""
    x0 = rng.uniform(0, 1, (M, 3))
    scale = 1e-3 * (1 + np.arange(K + 1))[None, :, None] * (1 + x0[:, None, 2:3])
    truth = x0[:, None, :] + scale * rng.standard_t(4, (M, K + 1, 3)) + bias
    truth[:, 0] = x0
    return x0, truth


def _predict(x0, K=10):
    return np.repeat(x0[:, None, :], K + 1, axis=1)


def test_conformal_margins_cover_jointly_over_k_and_groups():
    rng = np.random.default_rng(2)
    x0, truth = _synthetic(rng, 3000)
    m = calibrate_conformal(_predict, truth, np.arange(3000), GROUPS, REGIONS, level=0.9, seed=0)
    assert m.kind == "split-conformal" and set(m.group_names) == set(GROUPS)
    # fresh windows from the same distribution: joint coverage >= level (minus binomial noise)
    x1, t1 = _synthetic(rng, 4000)
    marg = m.evaluate_np(x1)  # (B, K+1, G)
    pred = _predict(x1)
    ok = np.ones(4000, dtype=bool)
    for g, spec in GROUPS.items():
        comps = spec if isinstance(spec, list) else spec["components"]
        side = "both" if isinstance(spec, list) else spec["side"]
        err = group_error(pred, t1, comps, side)
        ok &= (err <= marg[..., m.group(g)] + 1e-15).all(axis=1)
    cover = ok.mean()
    assert cover >= 0.9 - 3 * math.sqrt(0.09 / 4000), cover
    assert cover <= 0.97  # and not trivially wide
    # per-region lookup; one-sided errors
    assert m.region_of(np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.9]])).tolist() == [0, 1]
    e = group_error(np.array([[[0, 0, 1.0]]]), np.array([[[0, 0, 0.7]]]), [2], "below")
    assert e[0, 0] == pytest.approx(0.3)
    assert group_error(np.array([[[0, 0, 1.0]]]), np.array([[[0, 0, 0.7]]]), [2], "above")[0, 0] == 0.0


def test_conformal_state_round_trip_and_uncovered_states():
    rng = np.random.default_rng(3)
    x0, truth = _synthetic(rng, 400)
    regions = [{"name": "low", "box": {2: [0.0, 0.5]}}]
    m = calibrate_conformal(_predict, truth, np.arange(400), GROUPS, regions, level=0.8)
    m2 = ConformalMargin.from_state(m.state())
    x = rng.uniform(0, 1, (50, 3))
    np.testing.assert_array_equal(m.evaluate_np(x), m2.evaluate_np(x))
    out = m.evaluate_np(np.array([[0.0, 0.0, 0.9]]))
    assert np.isinf(out).all()  # in no region: never a finite radius
    # too few calibration windows for the level: +inf, never an optimistic margin
    few = calibrate_conformal(_predict, truth[:10], np.arange(10), GROUPS, regions, level=0.99)
    assert np.isinf(few.q).all()
    with pytest.raises(ValueError, match="side"):
        ConformalMargin(
            {"z": {"components": [0, 1], "side": "below"}}, regions, np.ones((1, 1, 3)), [1.0], [5], 0.9
        )


# ---------------------------------------------------------------------------------------- filter rows
class _FixedPredictor:
    """Predictions handed in by the test."""

    kind = "fixed"
    certificate = "none"

    def __init__(self, xs, Q, radii, K, Ts=0.01):
        self.xs, self.Q, self.radii, self.K, self.Ts = xs, Q, radii, K, Ts

    def __call__(self, X):
        i = [int(np.argmin(np.abs(self.xs[:, 0] - x).sum(1))) for x in X]  # the rows of the agents asked for
        return (
            self.xs[i],
            self.Q[i],
            {g: r[i].copy() for g, r in self.radii.items()},
            np.ones(len(i), dtype=bool),
        )


def _filter(world, pred, N, ground=True):
    return LandingCBFFilter(
        pred,
        Quadrotor(),
        HoverPD(Quadrotor()),
        N,
        ground_alpha=2.0,
        d_min=0.15,
        ground={"z0": 0.04, "curvature": 5.0} if ground else None,
    )


def test_ground_rows_are_the_exact_worst_case_and_their_gradient(world):
    rng = np.random.default_rng(4)
    K = 3
    pred = _FixedPredictor(None, None, None, K)
    f = _filter(world, pred, 1)
    P = np.c_[rng.uniform(-0.2, 0.2, (K + 1, 2)), rng.uniform(0.05, 0.4, K + 1)][None]
    rz = rng.uniform(0, 0.01, (1, K + 1))
    rxy = rng.uniform(0, 0.02, (1, K + 1))
    Bm = rng.normal(size=(1, K + 1, 3, 4))
    ub = rng.uniform(5, 9, (1, 4))
    a, b, h = f.ground_rows(P, rz, rxy, Bm, ub)
    # worst case over |dz| <= rz, ||dxy|| <= rxy: brute force on the boundary
    ang = np.linspace(0, 2 * np.pi, 721)
    for k in range(K + 1):
        xy = P[0, k, :2] + rxy[0, k] * np.c_[np.cos(ang), np.sin(ang)]
        brute = (P[0, k, 2] - rz[0, k]) - 0.04 - 5 * (xy**2).sum(1)
        assert h[0, k] <= brute.min() + 1e-12  # never optimistic
        assert h[0, k] == pytest.approx(
            brute.min(), abs=1e-6
        )  # the angle grid misses the worst point by ~1e-7

    # gradient of the robust barrier w.r.t. the predicted position, times Bm
    def hval(p, k):
        r = np.hypot(p[0], p[1])
        return p[2] - rz[0, k] - 0.04 - 5 * (r + rxy[0, k]) ** 2

    D = rng.normal(size=(1, K + 1, 3))  # drift of the predicted positions
    _, bD, _ = f.ground_rows(P, rz, rxy, Bm, ub, D)
    for k in range(K + 1):
        g = np.array([(hval(P[0, k] + d, k) - hval(P[0, k] - d, k)) / 2e-7 for d in 1e-7 * np.eye(3)])
        np.testing.assert_allclose(a[0, k], g @ Bm[0, k], rtol=1e-5, atol=1e-8)
        assert b[0, k] == pytest.approx(a[0, k] @ ub[0] - 2.0 * h[0, k])
        # with drift: a u >= a pi - alpha h - dh/dt along the backup
        assert bD[0, k] == pytest.approx(b[0, k] - g @ D[0, k], rel=1e-5, abs=1e-8)
    # the drifts as the filter's prediction step computes them (`_predict`: D (N, 3, K+1), k last)
    xs = np.zeros((1, K + 1, 16))
    xs[0, :, 2] = 0.5 - 0.3 * np.arange(K + 1) * 0.01
    x = hover_starts(world, [[0.0, 0.0, 0.5]])
    x[0, 6:9] = (0.1, -0.2, -0.3)
    Qi = np.repeat(np.eye(16)[None, None], K + 1, axis=1)
    f.pred = _FixedPredictor(xs, Qi, {g: np.zeros((1, K + 1)) for g in RADII}, K)
    u_b = np.full((1, 4), 7.0)
    # the "shift" drift is the predicted trajectory's own rate along k
    f.drift = "shift"
    Dk = f._predict(x, u_b)[2]
    np.testing.assert_allclose(Dk[0, 2, :], -0.3)
    # "flow": Q_k f_pi(x) with the nominal vector field; an identity sensitivity gives f_pi's velocity rows
    f.drift = "flow"
    np.testing.assert_allclose(
        f._predict(x, u_b)[2], np.broadcast_to([0.1, -0.2, -0.3], (1, K + 1, 3)).transpose(0, 2, 1)
    )
    # "end" (default): only the last step, where the horizon's end brings new trajectory into view
    f.drift = "end"
    De = f._predict(x, u_b)[2]
    np.testing.assert_array_equal(De[0, :, :-1], 0.0)
    np.testing.assert_allclose(De[0, :, -1], [0.1, -0.2, -0.3])


def test_pair_rows_are_never_optimistic(world):
    rng = np.random.default_rng(5)
    K = 2
    f = _filter(world, _FixedPredictor(None, None, None, K), 3, ground=False)
    P = rng.uniform(-0.4, 0.4, (3, K + 1, 3))
    pr = {
        "xy": rng.uniform(0, 0.05, (3, K + 1)),
        "z_below": rng.uniform(0, 0.05, (3, K + 1)),
        "z_above": rng.uniform(0, 0.05, (3, K + 1)),
    }
    Bm = rng.normal(size=(3, K + 1, 3, 4))
    ub = rng.uniform(5, 9, (3, 4))
    a, b, h = f.pair_rows(P, pr, Bm, ub, 0, [1, 2])
    for j_i, j in enumerate([1, 2]):
        for k in range(K + 1):
            # sample the uncertainty sets: xy discs, z intervals
            n = 4000
            t = rng.uniform(0, 2 * np.pi, (2, n))
            rr = np.sqrt(rng.uniform(0, 1, (2, n)))
            pi = P[0, k, :2] + (pr["xy"][0, k] * rr[0])[:, None] * np.c_[np.cos(t[0]), np.sin(t[0])]
            pj = P[j, k, :2] + (pr["xy"][j, k] * rr[1])[:, None] * np.c_[np.cos(t[1]), np.sin(t[1])]
            zi = P[0, k, 2] + rng.uniform(-pr["z_below"][0, k], pr["z_above"][0, k], n)
            zj = P[j, k, 2] + rng.uniform(-pr["z_below"][j, k], pr["z_above"][j, k], n)
            sampled = ((pi - pj) ** 2).sum(1) + (zi - zj) ** 2 - 0.15**2
            if h[j_i, k] >= 0:  # never optimistic: a certified pair is safe for every sampled truth
                assert sampled.min() >= 0
            rho = [np.hypot(pr["xy"][a, k], max(pr["z_below"][a, k], pr["z_above"][a, k])) for a in (0, j)]
            d = P[0, k] - P[j, k]
            assert h[j_i, k] == pytest.approx(d @ d - (0.15 + sum(rho)) ** 2)
            np.testing.assert_allclose(a[j_i, k], 2 * d @ Bm[0, k])


def test_filter_falls_back_when_the_backup_is_not_certified(world):
    K = 5
    x = hover_starts(world, [[0.0, 0.0, 0.5], [0.25, 0.0, 0.5]])
    xs = np.repeat(x[:, None], K + 1, axis=1)
    Q = np.repeat(np.repeat(np.eye(16)[None, None], K + 1, axis=1), 2, axis=0)
    radii = {g: np.zeros((2, K + 1)) for g in RADII}
    u0 = np.full((2, 4), 7.0)
    f = _filter(world, _FixedPredictor(xs, Q, radii, K), 2)
    U, infos = f(x, u0)
    assert not any(i.fallback for i in infos)
    # an infinite radius: fallback to pi(x) with the reason
    radii_inf = {g: r.copy() for g, r in radii.items()}
    radii_inf["z_below"][0, 3] = np.inf
    f2 = _filter(world, _FixedPredictor(xs, Q, radii_inf, K), 2)
    U2, infos2 = f2(x, u0)
    assert infos2[0].fallback and "not certified" in infos2[0].reason
    assert infos2[1].fallback and "neighbour 0" in infos2[1].reason
    pi = HoverPD(Quadrotor())(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(U2, pi)
    # a predicted backup below the pad: robust barrier < 0
    xs_low = xs.copy()
    xs_low[0, 2:, 2] = 0.03
    f3 = _filter(world, _FixedPredictor(xs_low, Q, radii, K), 2)
    _, infos3 = f3(x, u0)
    assert infos3[0].fallback and "robust barrier" in infos3[0].reason
    # inactive agents are passed through and are nobody's neighbour
    U4, infos4 = f2(x, u0, active=np.array([False, True]))
    assert infos4[0].status == "inactive" and not infos4[1].fallback
    np.testing.assert_array_equal(U4[0], u0[0])
    with pytest.raises(ValueError, match="expected"):
        f(x[:1], u0)


def test_max_acceleration_bounds_the_world(world):
    """The ground barrier's inter-sample margin needs |dv/dt| <= a_max: full and zero voltage near the
    ground, from the fastest rotor speeds of the data boxes."""
    a_max = world.max_acceleration
    x = hover_starts(world, [[0.0, 0.0, 0.041], [0.0, 0.0, 0.5]])
    x[:, 12:16] = 650.0
    for V in (14.8, 0.5):
        xt = torch.from_numpy(x)
        for _ in range(200):
            acc = world.world_xdot(xt, torch.full((2, 4), V, dtype=torch.float64))[:, 6:9]
            assert float(acc.norm(dim=1).max()) <= a_max
            xt = world.step(xt, torch.full((2, 4), V, dtype=torch.float64), 1e-3)
            xt[:, 2] = torch.clamp(xt[:, 2], min=0.041)
    assert 30 < a_max < 120


def test_landing_episode_applies_the_worlds_seeded_thrust_noise():
    """system.thrust_noise reaches the landing simulation (it once silently did not): a noisy world's episode
    differs from the noiseless one, is reproducible (the noise restarts at noise_seed every episode), and
    a different seed gives a different path."""
    starts = [[0.1, 0.0, 0.5], [-0.1, 0.1, 0.8]]

    def run(**kw):
        w = Quadrotor(ground_effect=True, **kw)
        return run_landing_episode(w, LandingPD(w), hover_starts(w, starts), duration=0.3).x

    quiet, noisy = run(), run(thrust_noise=0.5)
    again, other = run(thrust_noise=0.5), run(thrust_noise=0.5, noise_seed=1)
    np.testing.assert_array_equal(noisy, again)
    assert np.abs(noisy[..., 2] - quiet[..., 2]).max() > 1e-4
    assert np.abs(noisy[..., 2] - other[..., 2]).max() > 1e-5


def test_remainder_study_steps_the_noise_free_world_on_points_and_intervals(world):
    """scripts/quadrotor_remainder_study.py's world step is `Quadrotor.step(..., noise=False)`: on hover-ish
    states near the ground it is the step of the same world without noise (and `world_step_np`) to 1e-14, a
    noisy world's noise process is left as it was, and on Interval boxes (the certificate's use) it encloses
    the stepped points."""
    from kcbf.bounds.intervals import Interval, evaluate
    from kcbf.systems.quadrotor_np import world_step_np

    spec = importlib.util.spec_from_file_location("quadrotor_remainder_study",
                                                  REPO / "scripts" / "quadrotor_remainder_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    rng = np.random.default_rng(15)
    x = torch.from_numpy(_states(rng, 6, z=(0.05, 0.3)))
    pol, ts = HoverPD(world), 0.01
    u = pol(x)
    clean = world.step(x, u, ts)
    noisy = Quadrotor(**{**world.config(), "thrust_noise": 0.05})
    step = study.world_step(noisy, pol, ts)
    torch.testing.assert_close(step(x), clean, rtol=0, atol=1e-14)
    np.testing.assert_allclose(world_step_np(noisy, x.numpy(), u.numpy(), ts), clean.numpy(), rtol=0,
                               atol=1e-14)
    first = noisy.step(x, u, ts)  # the noise process starts as a fresh world's: no draw was taken above
    assert torch.equal(first, Quadrotor(**noisy.config()).step(x, u, ts))
    assert (first - clean).abs().max() > 1e-6
    r = 1e-4
    y, owner, jumps = evaluate(step, Interval(x - r, x + r))
    assert torch.equal(owner, torch.arange(6)) and not jumps.any()  # no branch splits these boxes
    got = step(x + torch.from_numpy(rng.uniform(-r, r, (6, 16))))
    tol = 1e-12 * (1 + got.abs())
    assert ((got >= y.lo - tol) & (got <= y.hi + tol)).all()


def test_legacy_alone_hits_the_ground_fast_and_metrics_say_so(world):
    """Scenario 1 without any ground barrier: the legacy lander's 2 m/s is the impact speed (> 0.9 m/s)."""
    starts = hover_starts(world, [[0.1299, -0.075, 0.6], [0.0, 0.15, 0.9]])
    roll = run_landing_episode(world, LandingPD(world), starts, duration=2.0)
    m = landing_metrics(roll, {"z0": 0.04, "curvature": 5.0})
    assert m["all_landed"] and m["max_impact_speed_m_s"] > 0.9
    q = m["quadrotors"]
    assert all(r["landing_time_s"] < 2.0 for r in q)
    assert q[0]["landing_time_s"] < q[1]["landing_time_s"]  # the lower one first
    assert m["collisions"] == 0 and m["min_pairwise_distance_m"] > 0.15
    # the landed quadrotor stays where it touched down
    i_land = int(round(q[0]["landing_time_s"] / 5e-3))
    np.testing.assert_array_equal(roll.x[i_land, 0], roll.x[-1, 0])
    with pytest.raises(ValueError, match="starts"):
        hover_starts(world, [[0.0, 0.0]])


# ---------------------------------------------------------------------------------------- data
def test_numpy_rollout_is_the_torch_rollout(world):
    from kcbf.data.landing import rollout_np

    rng = np.random.default_rng(6)
    x0 = _states(rng, 4, z=(0.06, 0.5))
    backup = HoverPD(world, land_altitude=None)
    with torch.no_grad():
        ref = rollout(world, backup, torch.from_numpy(x0), 1e-3, 0.01, 11).numpy()
    out = rollout_np(world, backup, x0, 1e-3, 0.01, 11)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="multiple"):
        rollout_np(world, backup, x0, 3e-3, 0.01, 11)
    # with thrust noise: the same seeded process as Quadrotor.step, so the same noisy trajectories
    noisy = Quadrotor(ground_effect=True, thrust_noise=0.5)
    with torch.no_grad():
        ref_n = rollout(noisy, backup, torch.from_numpy(x0), 1e-3, 0.01, 11).numpy()
    noisy.reset_noise()
    out_n = rollout_np(noisy, backup, x0, 1e-3, 0.01, 11)
    np.testing.assert_allclose(out_n, ref_n, rtol=1e-12, atol=1e-9)
    assert np.abs(out_n - out).max() > 1e-5  # and the noise is really there


def test_on_policy_landing_data(world):
    from kcbf.data.landing import collect_landing_data

    backup = HoverPD(world, land_altitude=0.041)
    ds = collect_landing_data(
        world,
        backup,
        40,
        21,
        0.01,
        1e-3,
        seed=3,
        n_runs=30,
        near_ground_share=0.5,
        jitter=0.0,
        progress=False,
        descent={"run_time": 1.5},
    )
    assert ds.x.shape == (40, 21, 16) and ds.meta["source"].startswith("simulated, on-policy")
    x0 = ds.x[:, 0]
    assert (x0[:, 2] < 0.25).sum() == 20  # the near-ground share
    assert (x0[:, 8] <= 0.3).all() and (x0[:, 2] >= 0.042 - 1e-12).all()
    ended = ds.lengths < 21
    for i in np.flatnonzero(ended):  # ends exactly at ground contact
        assert ds.x[i, ds.lengths[i] - 1, 2] <= 0.041 < ds.x[i, ds.lengths[i] - 2, 2]


def test_clarabel_and_cvxpy_paths_give_the_same_input(world):
    """Issue 4: both QP paths of the landing filter return the same input to 1e-6 (active constraints)."""
    rng = np.random.default_rng(7)
    K = 20
    x = hover_starts(world, [[0.0, 0.0, 0.3], [0.15, 0.05, 0.5], [-0.1, 0.2, 0.8]])
    t = np.arange(K + 1)[None, :, None]
    xs = np.repeat(x[:, None], K + 1, axis=1)
    xs[:, :, 2] -= 0.012 * t[..., 0]  # predicted backups sinking towards the pad and towards each other
    xs[:, :, 0] -= 0.004 * t[..., 0] * np.sign(x[:, None, 0] + 1e-3)
    Q = 1e-4 * rng.normal(size=(3, K + 1, 16, 16))
    radii = {g: np.full((3, K + 1), 0.002) for g in RADII}
    outs = {}
    for backend in ("clarabel", "cvxpy"):
        f = LandingCBFFilter(
            _FixedPredictor(xs, Q, radii, K),
            Quadrotor(),
            HoverPD(Quadrotor()),
            3,
            ground_alpha=2.0,
            ground={"z0": 0.04, "curvature": 5.0},
            backend=backend,
            drift="none",
        )
        outs[backend] = f(x, np.full((3, 4), 3.0))
    (Ua, ia), (Ub, ib) = outs["clarabel"], outs["cvxpy"]
    assert [i.fallback for i in ia] == [i.fallback for i in ib]
    assert sum(i.n_active > 0 for i in ia if not i.fallback) >= 1  # the comparison means something
    np.testing.assert_allclose(Ua, Ub, atol=1e-6)


def test_torque_weighted_qp_moves_the_collective_and_keeps_every_row(world):
    """filter.torque_weight: the QP in collective / roll / pitch / yaw voltage patterns. Its input meets every
    row and the voltage box; with weight 1 it is the plain QP's input; with weight 100 almost all of the
    change from the lander's input is collective (the lander here asks for an asymmetric, tilting input)."""
    rng = np.random.default_rng(8)
    K = 20
    x = hover_starts(world, [[0.0, 0.0, 0.3]])
    t = np.arange(K + 1)[None, :, None]
    xs = np.repeat(x[:, None], K + 1, axis=1)
    xs[:, :, 2] -= 0.012 * t[..., 0]  # the predicted backup sinks towards the pad
    Q = 1e-4 * rng.normal(size=(1, K + 1, 16, 16))
    Q[:, :, 2, 12:16] += 2e-4 * t[0, :, :1] / K  # rotor speeds raise the predicted altitude
    radii = {g: np.full((1, K + 1), 0.002) for g in RADII}
    u0 = np.array([[1.0, 6.0, 2.0, 5.0]])

    def run(w):
        f = LandingCBFFilter(
            _FixedPredictor(xs, Q, radii, K),
            world,
            HoverPD(world),
            1,
            ground_alpha=2.0,
            ground={"z0": 0.04, "curvature": 5.0},
            drift="none",
            torque_weight=w,
        )
        U, info = f(x, u0)
        G, b = f._G[: K + 1].copy(), f._b[: K + 1].copy()  # normalised rows of the last solve
        return U[0], info[0], G, b

    u1, i1, G, b = run(1.0)
    plain = LandingCBFFilter(
        _FixedPredictor(xs, Q, radii, K),
        world,
        HoverPD(world),
        1,
        ground_alpha=2.0,
        ground={"z0": 0.04, "curvature": 5.0},
        drift="none",
    )
    np.testing.assert_allclose(u1, plain(x, u0)[0][0], atol=1e-6)
    u100, i100, G, b = run(100.0)
    assert not i1.fallback and not i100.fallback and i100.n_active > 0
    assert (G @ u100 >= b - 1e-6).all()
    assert (u100 >= world.u_min.numpy() - 1e-9).all() and (u100 <= world.u_max.numpy() + 1e-9).all()
    mix = 0.5 * np.array([[1, -1, -1, -1], [1, -1, 1, 1], [1, 1, 1, -1], [1, 1, -1, 1]], dtype=float)  # SPEC
    d1, d100 = mix.T @ (u1 - u0[0]), mix.T @ (u100 - u0[0])  # change in (collective, roll, pitch, yaw)
    assert np.abs(d100[1:]).max() < 0.05 * abs(d100[0]) and np.abs(d1[1:]).max() > 0.1 * abs(d1[0])
    with pytest.raises(ValueError, match="torque_weight"):
        LandingCBFFilter(
            _FixedPredictor(xs, Q, radii, K),
            world,
            HoverPD(world),
            1,
            torque_weight=0.5,
            ground={"z0": 0.04, "curvature": 5.0},
        )


def test_dropping_box_redundant_rows_keeps_the_input(world):
    """filter.drop_redundant (default): rows every voltage in the box meets are left out and a smaller
    prebuilt QP is solved; the input is the full QP's (three agents, ground and pair rows, both costs)."""
    rng = np.random.default_rng(7)
    K = 20
    x = hover_starts(world, [[0.0, 0.0, 0.3], [0.15, 0.05, 0.5], [-0.1, 0.2, 0.8]])
    t = np.arange(K + 1)[None, :, None]
    xs = np.repeat(x[:, None], K + 1, axis=1)
    xs[:, :, 2] -= 0.012 * t[..., 0]
    xs[:, :, 0] -= 0.004 * t[..., 0] * np.sign(x[:, None, 0] + 1e-3)
    Q = 3e-6 * rng.normal(size=(3, K + 1, 16, 16))  # weak authority: far rows hold for every voltage
    radii = {g: np.full((3, K + 1), 0.002) for g in RADII}
    for w in (1.0, 10.0):
        out = {}
        for drop in (False, True):
            f = LandingCBFFilter(
                _FixedPredictor(xs, Q, radii, K),
                world,
                HoverPD(world),
                3,
                ground_alpha=2.0,
                ground={"z0": 0.04, "curvature": 5.0},
                drift="none",
                torque_weight=w,
                drop_redundant=drop,
            )
            out[drop] = f(x, np.full((3, 4), 3.0))
        (Ua, ia), (Ub, ib) = out[False], out[True]
        assert [i.fallback for i in ia] == [i.fallback for i in ib]
        solved = [i for i in ib if not i.fallback]
        assert solved and all(i.extra["qp_rows"] < 3 * (K + 1) for i in solved)  # rows were dropped
        assert any(i.extra["qp_rows"] > 0 for i in solved)  # and some kept
        assert sum(i.n_active > 0 for i in ib if not i.fallback) >= 1  # the comparison means something
        np.testing.assert_allclose(Ua, Ub, atol=1e-6)


def test_pair_rows_use_their_own_class_k_gain(world):
    """filter.pair_alpha: the pairwise rows' -alpha h term uses pair_alpha, the ground rows ground_alpha."""
    K = 10
    x = hover_starts(world, [[0.0, 0.0, 0.5], [0.2, 0.0, 0.5]])
    xs = np.repeat(x[:, None], K + 1, axis=1)
    Q = np.zeros((2, K + 1, 16, 16))
    radii = {g: np.full((2, K + 1), 0.01) for g in RADII}
    kw = dict(ground={"z0": 0.04, "curvature": 5.0}, drift="none")
    f = LandingCBFFilter(
        _FixedPredictor(xs, Q, radii, K), world, HoverPD(world), 2, ground_alpha=150.0, pair_alpha=2.0, **kw
    )
    g = LandingCBFFilter(_FixedPredictor(xs, Q, radii, K), world, HoverPD(world), 2, ground_alpha=150.0, **kw)
    P = xs[:, :, :3]
    Bm = np.zeros((2, K + 1, 3, 4))
    pr = {k: v.copy() for k, v in radii.items()}
    ub = np.full((2, 4), 7.0)
    _, bf, h = f.pair_rows(P, pr, Bm, ub, 0, [1])
    _, bg, _ = g.pair_rows(P, pr, Bm, ub, 0, [1])
    np.testing.assert_allclose(bf, -2.0 * h)
    np.testing.assert_allclose(bg, -150.0 * h)
    zb = np.full((2, K + 1), 0.01)
    _, b_ground, hg = f.ground_rows(P, zb, zb, Bm, ub)
    np.testing.assert_allclose(b_ground, -150.0 * hg)


# ---------------------------------------------------------------------------------------- first-order bound
@pytest.fixture(scope="module")
def small_landing_bound(world):
    """A K = 10 model and bound with first-order terms on on-policy data (small)."""
    from kcbf import pipeline
    from kcbf.bounds.build import build_error_bound
    from kcbf.config import load_config
    from kcbf.data.landing import collect_landing_data

    backup = HoverPD(world, land_altitude=0.041)
    data = collect_landing_data(
        world, backup, 120, 16, 0.01, 1e-3, seed=5, n_runs=40, progress=False, descent={"run_time": 2.0}
    )
    cfg = load_config(
        [
            "progress=false",
            "logger=none",
            "experiment=quadrotor_landing",
            "horizon=10",
            "edmd.max_spectral_radius=null",
        ]
    )
    model = pipeline.fit_model(cfg, world, data, backup=backup)
    kw = dict(n_candidates=8, ood_margin=0.05, prop2=False, groups={"xy": [0, 1], "z": [2]},
              gains="estimated")  # as the landing experiment (bound.gains=estimated)
    sym = world.symmetry("position_xy")
    b1 = build_error_bound(model, data, backup, sym, ts=1e-3, first_order={"anchors": 300, "pairs": 3}, **kw)
    b0 = build_error_bound(model, data, backup, sym, ts=1e-3, **kw)
    return model, backup, b0, b1


def test_first_order_bound_covers_and_is_tighter(world, small_landing_bound):
    from kcbf.data.landing import rollout_np

    model, backup, b0, b1 = small_landing_bound
    fo = b1.first_order
    assert fo["S"].dtype == np.float32 and fo["S"].shape[1:] == (11, 3, 14) and (fo["M"] >= 0).all()
    # hidden states: anchors moved by a little in the distance coordinates (x, y shifted freely)
    rng = np.random.default_rng(8)
    xa = b1.anchors[fo["index"][:60]]
    x = (
        xa
        + 0.003 * rng.normal(size=xa.shape) * np.r_[10, 10, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 300, 300, 300, 300]
    )
    x[:, 2] = np.maximum(x[:, 2], 0.045)
    true = rollout_np(world, backup, x, 1e-3, 0.01, 11)
    xs, _ = model.predict_np(x)
    ok = np.ones(len(x), dtype=bool)
    e1, i1 = b1.evaluate_np(x, xs, ok)
    e0, i0 = b0.evaluate_np(x, xs, ok)
    err = np.linalg.norm(xs[..., :3] - true[..., :3], axis=-1)
    assert (err <= e1 + 1e-12).all()  # sound on these states (the remainder constant is an estimate)
    assert (np.abs(xs[..., 2] - true[..., 2]) <= i1["parts"]["z"] + 1e-12).all()
    assert (np.linalg.norm(xs[..., :2] - true[..., :2], axis=-1) <= i1["parts"]["xy"] + 1e-12).all()
    assert (e1 <= e0 + 1e-12).all() and np.median(e1[:, -1]) < 0.7 * np.median(e0[:, -1])
    assert (i1["parts"]["z"] <= e1 + 1e-15).all()
    # at an anchor itself the first-order candidate is the model's exact error there
    xa = b1.anchors[fo["index"][:5]]
    xs_a, _ = model.predict_np(xa)
    e_a, _ = b1.evaluate_np(xa, xs_a, np.ones(5, dtype=bool))
    exact = np.linalg.norm(
        b1.symmetry.apply(xa, b1.rel_future[fo["index"][:5], None])[:, 0] - xs_a[..., :3], axis=-1
    )
    np.testing.assert_allclose(e_a, exact, atol=1e-9)


def test_one_sided_z_parts_hold_against_an_independent_integrator(world, small_landing_bound):
    """The bound's one-sided z parts (how far the true z lies below / above the prediction, the signed model
    term with the flow term both ways) on hidden near-ground states: they hold against scipy's DOP853 at every
    k, never exceed the two-sided part, are tighter on one side where the model's error has a sign, and
    swapped (below for above) they fail: the sign is what they are about."""
    model, backup, _, b1 = small_landing_bound
    assert {"z_below", "z_above", "xy", "z"} <= set(b1.part_names())
    rng = np.random.default_rng(11)
    fo = b1.first_order
    low = fo["index"][b1.anchors[fo["index"], 2] < 0.3][:40]  # first-order anchors near the ground
    xa = b1.anchors[low]
    scale = np.r_[10, 10, np.ones(10), np.full(4, 300)]  # x, y are free (translation); rotor speeds in rad/s
    x = xa + 0.002 * rng.normal(size=xa.shape) * scale
    x[:, 2] = np.maximum(x[:, 2], 0.045)
    true = dop853_backup(world, backup, x, model.K, 0.01, 1e-3)
    xs, _ = model.predict_np(x)
    _, info = b1.evaluate_np(x, xs, np.ones(len(x), dtype=bool))
    p = info["parts"]
    below = xs[..., 2] - true[..., 2]  # > 0: the truth lies below the prediction
    assert np.isfinite(p["z_below"]).all() and (p["z_below"] >= 0).all() and (p["z_above"] >= 0).all()
    assert (below <= p["z_below"] + 1e-12).all() and (-below <= p["z_above"] + 1e-12).all()
    assert (p["z_below"] <= p["z"]).all() and (p["z_above"] <= p["z"]).all()
    assert (np.minimum(p["z_below"], p["z_above"])[:, 1:] < 0.5 * p["z"][:, 1:]).mean() > 0.5
    swapped_fails = (below > p["z_above"] + 1e-12).any() or (-below > p["z_below"] + 1e-12).any()
    assert swapped_fails


def test_first_order_bound_survives_the_checkpoint(world, small_landing_bound, tmp_path):
    from kcbf.export import Controller, load_controller

    model, backup, _, b1 = small_landing_bound
    ctrl = Controller(world, backup, model, b1, 0.01, 1e-3)
    ctrl2 = load_controller(ctrl.save(tmp_path / "c.pt"))
    x = b1.anchors[:20] + 1e-3
    xs, _ = model.predict_np(x)
    ok = np.ones(20, dtype=bool)
    (e, i), (e2, i2) = b1.evaluate_np(x, xs, ok), ctrl2.bound.evaluate_np(x, xs, ok)
    np.testing.assert_array_equal(e, e2)
    np.testing.assert_array_equal(i["parts"]["z"], i2["parts"]["z"])


def test_locally_normalised_margins_follow_the_difficulty():
    """Errors twice as large where x2 > 0.5: local margins there are larger, joint coverage still holds."""
    rng = np.random.default_rng(9)

    def make(M):
        x0, truth = _synthetic(rng, M)
        hard = x0[:, 1] > 0.5
        truth[hard, 1:] = x0[hard, None, :] + 2 * (truth[hard, 1:] - x0[hard, None, :])
        return x0, truth

    x0, truth = make(4000)
    regions = [{"name": "all", "box": {}}]
    m = calibrate_conformal(_predict, truth, np.arange(4000), GROUPS, regions, level=0.9, local_k=16)
    m2 = ConformalMargin.from_state(m.state())
    x1, t1 = make(4000)
    marg = m2.evaluate_np(x1)
    hard = x1[:, 1] > 0.5
    ratio = np.median(marg[hard, -1, 0]) / np.median(marg[~hard, -1, 0])
    assert 1.5 < ratio < 2.6
    err = group_error(_predict(x1), t1, [0, 1], "both")
    assert (err <= marg[..., m.group("xy")]).all(axis=1).mean() >= 0.85


def test_ridge_difficulty_is_smooth_covers_and_follows_the_errors():
    """Ridge-normalised margins (margin.local_model=ridge): errors grow like 1 + 3 x2^2, so the fitted
    difficulty must rise with x2 (smoothly: its gradient matches finite differences), joint coverage holds on
    fresh windows, and it survives the checkpoint state."""
    rng = np.random.default_rng(11)

    def make(M):
        x0, truth = _synthetic(rng, M)
        f = 1 + 3 * x0[:, 1] ** 2
        truth[:, 1:] = x0[:, None, :] + f[:, None, None] * (truth[:, 1:] - x0[:, None, :])
        return x0, truth

    x0, truth = make(4000)
    regions = [{"name": "all", "box": {}}]
    m = calibrate_conformal(
        _predict,
        truth,
        np.arange(4000),
        GROUPS,
        regions,
        level=0.9,
        local_model="ridge",
        local_coords=[1, 2],
        local_floor=0.01,
    )
    m2 = ConformalMargin.from_state(m.state())
    x1, t1 = make(4000)
    marg = m2.evaluate_np(x1)
    np.testing.assert_array_equal(marg, m.evaluate_np(x1))
    lo, hi = x1[:, 1] < 0.3, x1[:, 1] > 0.7
    ratio = np.median(marg[hi, -1, 0]) / np.median(marg[lo, -1, 0])
    assert 1.6 < ratio < 3.5  # true ratio of the error scales ~ (1 + 3 * 0.85^2) / (1 + 3 * 0.15^2) = 2.8
    covered = np.ones(4000, dtype=bool)
    for g, c in GROUPS.items():
        comps, side = (c["components"], c["side"]) if isinstance(c, dict) else (c, "both")
        covered &= (group_error(_predict(x1), t1, comps, side) <= marg[..., m.group(g)] + 1e-12).all(axis=1)
    assert covered.mean() >= 0.88
    # gradient of log d: finite differences, 0 along coordinates it does not use
    x = rng.uniform(0.2, 0.8, (5, 3))
    r = np.zeros(5, dtype=np.int64)
    val, grad = m.log_difficulty_and_grad(x, r)
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (m.log_difficulty_and_grad(x + e, r)[0] - m.log_difficulty_and_grad(x - e, r)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-5, atol=1e-8)
    assert (grad[:, 0] == 0).all()
    with pytest.raises(ValueError, match="local_model"):
        calibrate_conformal(_predict, truth, np.arange(4000), GROUPS, regions, local_model="gp")
    with pytest.raises(ValueError, match="local_coords"):
        calibrate_conformal(
            _predict, truth, np.arange(4000), GROUPS, regions, local_model="ridge", local_coords=[7]
        )


def test_margins_are_infinite_outside_the_calibrated_support():
    """support_pad: states outside the box of the calibration starts get +inf (not certified); `at` reads
    regions and support at a mapped state (here: x2 folded into [0, 1] by |x2|)."""
    rng = np.random.default_rng(12)
    x0, truth = _synthetic(rng, 1000)
    regions = [{"name": "all", "box": {}}]
    m = calibrate_conformal(_predict, truth, np.arange(1000), GROUPS, regions, level=0.9, support_pad=0.0)
    m2 = ConformalMargin.from_state(m.state())
    inside = np.array([[0.5, 0.5, 0.5]])
    outside = np.array([[0.5, 1.2, 0.5]])
    assert np.isfinite(m2.evaluate_np(inside)).all() and np.isinf(m2.evaluate_np(outside)).all()
    np.testing.assert_allclose(m2.support[0], x0.min(axis=0))
    np.testing.assert_allclose(m2.support[1], x0.max(axis=0))
    fold = lambda x: np.abs(x)  # noqa: E731
    ma = calibrate_conformal(
        _predict, truth, np.arange(1000), GROUPS, regions, level=0.9, support_pad=0.0, at=fold
    )
    assert np.isfinite(ma.evaluate_np(fold(-inside))).all() and np.isinf(ma.evaluate_np(-inside)).all()
    no_support = calibrate_conformal(_predict, truth, np.arange(1000), GROUPS, regions, level=0.9)
    assert no_support.support is None and np.isfinite(no_support.evaluate_np(outside)).all()


def test_descents_with_input_noise_leave_the_lander_and_keep_the_voltage_bounds(world):
    """data.descent.input_noise: the recorded descents cover rotor speeds and body rates the noiseless
    lander never reaches (what a safety filter's voltages do), and 0 reproduces the noiseless pool."""
    from kcbf.data.landing import simulate_descents

    backup = HoverPD(world, land_altitude=0.041)
    kw = dict(run_time=0.6, record_every=0.05, descent_speed=(1.0, 2.0), z_range=(0.8, 1.5))
    quiet = simulate_descents(world, backup, 20, np.random.default_rng(5), **kw)
    again = simulate_descents(world, backup, 20, np.random.default_rng(5), input_noise=0.0, **kw)
    np.testing.assert_array_equal(quiet, again)
    noisy = simulate_descents(world, backup, 20, np.random.default_rng(5), input_noise=6.0, **kw)
    spread = lambda a, c: a[:, c].max() - a[:, c].min()  # noqa: E731
    assert spread(noisy, 12) > 1.5 * spread(quiet, 12)  # rotor speed 1
    assert np.abs(noisy[:, 9:11]).max() > 2 * np.abs(quiet[:, 9:11]).max()  # roll / pitch rates
    # the voltages stay in [u_min, u_max]: rotor speeds stay below the full-voltage equilibrium
    a, b = world.k_t, 1.0 / (world.K_v**2 * world.motor_resistance)
    c = -world.voltage_max / (world.K_v * world.motor_resistance)
    om_max = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert noisy[:, 12:16].max() <= om_max + 1e-6
    with pytest.raises(ValueError, match="input_noise"):
        simulate_descents(world, backup, 2, np.random.default_rng(0), input_noise=-1.0, **kw)


def test_legacy_with_one_target_per_agent(world):
    """The swap's lander: each quadrotor tracks its own target; hovering at it asks for the hover input."""
    lp = LandingPD(
        world, target_position=[[0.6, 0.0, 1.0], [-0.6, 0.0, 1.0]], target_velocity=[0.0, 0.0, 0.0]
    )
    x = hover_starts(world, [[0.6, 0.0, 1.0], [-0.6, 0.0, 1.0]])
    u = lp.policy(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(u, 7.58648, atol=1e-12)
    with pytest.raises(ValueError, match="per-agent targets"):
        lp.policy(torch.from_numpy(np.repeat(x[:1], 3, axis=0)))


# ---------------------------------------------------------------------------------------- pipeline
def test_landing_pipeline_end_to_end_small(tmp_path):
    """train -> controller.pt (bound with first-order terms and groups, conformal margins) -> evaluate for the
    three variants -> metrics.json, rollouts, Fig. 2; at a tiny size, through the one training pipeline."""
    import json

    from kcbf import pipeline
    from kcbf.config import load_config
    from kcbf.export import load_controller

    ov = [
        "progress=false",
        "logger=none",
        "experiment=quadrotor_landing",
        "horizon=20",
        "data.n_samples=31",
        "data.n_trajectories=160",
        "data.collector.n_runs=30",
        "data.collector.descent.run_time=1.5",
        "bound.max_anchors=800",
        "bound.first_order.anchors=60",
        "margin.calibration_scale=1.0",
        "scenario.descent_states=50",
        "scenario.duration=0.3",
        "edmd.max_spectral_radius=null",
    ]
    cfg = load_config(ov)
    m = pipeline.train(cfg, tmp_path / "train")
    assert m["final_descent"]["n_states"] == 50 and 0 <= m["final_descent"]["sound_coverage_joint"] <= 1
    ctrl = load_controller(tmp_path / "train" / "controller.pt", system="quadrotor")
    assert (
        ctrl.margin is not None
        and ctrl.margin.kind == "split-conformal"
        and ctrl.bound.first_order is not None
    )
    cfg = load_config([*ov, f"checkpoint={tmp_path / 'train' / 'controller.pt'}"])
    out = pipeline.evaluate(cfg, tmp_path / "eval")
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert (
        set(saved["variants"]) == {"1", "2", "3"} and saved["variants"]["3"]["certificate"] == "statistical"
    )
    assert saved["variants"]["2"]["certificate"] == "model"
    for v in ("1", "2", "3"):
        m = out["variants"][v]
        for q in range(3):
            keys = (
                "landed",
                "impact_speed_m_s",
                "min_ground_barrier",
                "min_pairwise_distance_m",
                "intervention",
            )
            assert all(f"q{q}_{k}" in m for k in keys)
        assert "q3_landed" not in m
        assert (tmp_path / "eval" / f"rollout_{v}.npz").exists()
    assert (tmp_path / "eval" / "landing.png").stat().st_size > 10_000


def test_numpy_step_methods_equal_the_torch_ones(world):
    """The filters' per-step path uses pi_np, g_np, terminal_barrier_np, certified_region_np."""
    from kcbf.backup.dubins import BrakeAndTurn
    from kcbf.systems.dubins import DubinsCar

    rng = np.random.default_rng(10)
    car = DubinsCar()
    cases = [
        (
            car,
            BrakeAndTurn(car),
            np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(-0.3, 0.3, 50), rng.uniform(-4, 4, 50)],
        ),
        (world, HoverPD(world), _states(rng, 50)),
    ]
    for system, policy, x in cases:
        xt = torch.from_numpy(x)
        np.testing.assert_allclose(policy.pi_np(x), policy(xt).numpy(), rtol=1e-14, atol=1e-12)
        np.testing.assert_array_equal(system.g_np(x), system.g(xt).numpy())
        h, gh = policy.terminal_barrier_np(x)
        ht, ght = policy.terminal_barrier(xt)
        np.testing.assert_allclose(h, ht.numpy(), rtol=1e-15)
        np.testing.assert_allclose(gh, ght.numpy(), rtol=1e-15)
        np.testing.assert_array_equal(policy.certified_region_np(x), policy.certified_region(xt).numpy())


@pytest.mark.slow
def test_seeded_landing_bound_and_scenario_3(tmp_path):
    """Issue 7 at full size (~2 min): on >= 500 hidden states of a slow final descent the sound bound (with
    its first-order term) covers the true backup jointly over k = 0..100, certifies no unsafe state, and
    certifies more of the truly safe ones than the zeroth-order bound's 0-18% baseline lower end; then the
    seeded scenario 3 lands all three quadrotors at <= 0.3 m/s, 0.15 m apart or more, true ground barrier
    >= 0 until touchdown, under the statistical margins (metrics say so), and again under the sound bound
    (filter.certificate=sound: its one-sided z parts; kind "estimated"), which certifies at least half of the
    truly safe final-descent states (53.4% measured, 11.2% with the two-sided z part)."""
    import json

    from kcbf import pipeline
    from kcbf.config import load_config

    cfg = load_config(["progress=false", "logger=none", "experiment=quadrotor_landing"])
    m = pipeline.train(cfg, tmp_path / "train")
    fd = m["final_descent"]
    print("\nfinal descent:", fd)
    assert fd["n_states"] >= 500 and fd["truly_safe"] >= 400
    assert fd["sound_coverage_joint"] == 1.0 and fd["sound_certified_unsafe"] == 0
    assert fd["sound_certified_share_of_safe"] >= 0.5 > fd["sound_two_sided_certified_share_of_safe"]
    assert fd["margin_certified_unsafe"] == 0
    cfg_args = [
        "progress=false",
        "logger=none",
        "experiment=quadrotor_landing",
        "scenario.variant=3",
        f"checkpoint={tmp_path / 'train' / 'controller.pt'}",
    ]
    pipeline.evaluate(load_config(cfg_args), tmp_path / "eval")
    v3 = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    print("scenario 3:", [(v3[f"q{q}_landing_time_s"], v3[f"q{q}_impact_speed_m_s"]) for q in range(3)])
    assert v3["all_landed"] and v3["certificate"] == "statistical"
    assert v3["max_impact_speed_m_s"] <= 0.3 and v3["collisions"] == 0
    assert v3["min_pairwise_distance_m"] >= 0.15 and v3["min_ground_barrier"] >= 0.0
    pipeline.evaluate(load_config([*cfg_args, "filter.certificate=sound"]), tmp_path / "eval_sound")
    v3s = json.loads((tmp_path / "eval_sound" / "metrics.json").read_text())
    print("scenario 3, sound:", [(v3s[f"q{q}_landing_time_s"], v3s[f"q{q}_impact_speed_m_s"])
                                 for q in range(3)])
    assert v3s["all_landed"] and v3s["certificate"] == "sound" and v3s["certificate_kind"] == "estimated"
    assert v3s["max_impact_speed_m_s"] <= 0.3 and v3s["collisions"] == 0
    assert v3s["min_pairwise_distance_m"] >= 0.15 and v3s["min_ground_barrier"] >= 0.0
