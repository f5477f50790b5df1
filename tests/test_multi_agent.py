"""Decentralised multi-agent filter (paper V.B): batched prediction, pairwise rows, pruning, episodes,
metrics, pipeline outputs, Monte Carlo."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _helpers import small_cfg

from kcbf import load_controller, pipeline
from kcbf.backup.base import rollout
from kcbf.eval.metrics import swarm_metrics
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter, distance_barrier_rows
from kcbf.safety.multi_agent import DecentralisedCBFFilter, slot_sizes
from kcbf.sim.multi_agent import make_swap_legacies, run_swarm_episode, swap_layout


@pytest.fixture(scope="module")
def ckpt(small_dubins_checkpoint):
    return small_dubins_checkpoint


@pytest.fixture(scope="module")
def ctrl(ckpt):
    return load_controller(ckpt)


def _states(n, seed, spread=0.6):
    rng = np.random.default_rng(seed)
    return np.c_[
        rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.0, 0.15, n), rng.uniform(-np.pi, np.pi, n)
    ]


def _min_distance(roll) -> float:
    p = roll.x_fine[:, :, :2]
    D = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    i = np.arange(p.shape[1])
    D[:, i, i] = np.inf
    return float(D.min())


# ---- the three "done when" tests --------------------------------------------------------------------------
def test_two_robots_head_on_collide_unfiltered_not_filtered(ctrl):
    X0 = np.array([[-0.6, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, np.pi]])
    goals = np.array([[0.6, 0.0], [-0.6, 0.0]])
    legacy = make_swap_legacies(ctrl.system, X0, goals)
    raw = run_swarm_episode(ctrl.system, X0, legacy, None, duration=30.0)
    m_raw = swarm_metrics(raw, [], legacy)
    assert m_raw["min_pairwise_distance_m"] < 0.16 and m_raw["collisions_robot_robot"] >= 1
    legacy = make_swap_legacies(ctrl.system, X0, goals)
    filt = DecentralisedCBFFilter(ctrl, 2, [], alpha=1.1)
    roll = run_swarm_episode(ctrl.system, X0, legacy, filt, duration=30.0)
    m = swarm_metrics(roll, [], legacy)
    assert m["collisions"] == 0 and m["min_pairwise_distance_m"] >= 0.16
    assert _min_distance(roll) == pytest.approx(m["min_pairwise_distance_m"])
    assert m["all_completed"]  # the backup's left turn breaks the symmetry: they pass each other


def test_batched_prediction_equals_single_predictions(ctrl):
    X = _states(7, 0)
    xs, Q, e, info = ctrl.step_quantities(X)
    for i in range(len(X)):
        xs1, Q1, e1, info1 = ctrl.step_quantities(X[i : i + 1].copy())
        np.testing.assert_allclose(xs[i], xs1[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(Q[i], Q1[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(e[i], e1[0], rtol=0, atol=1e-12)
        assert info["mu"][i] == pytest.approx(info1["mu"][0], abs=1e-12)
        xt, Qt = ctrl.predict(torch.from_numpy(X[i : i + 1].copy()))  # the torch path agrees too
        np.testing.assert_allclose(xs[i], xt[0].numpy(), atol=1e-12)
        np.testing.assert_allclose(Q[i], Qt[0].numpy(), atol=1e-12)
    filt = DecentralisedCBFFilter(ctrl, 7, [], alpha=1.1, prune=False)
    calls = []
    orig = ctrl.step_quantities

    def counting(x, *args):
        calls.append(x.shape)
        return orig(x, *args)

    ctrl.step_quantities = counting
    try:
        filt(X, np.zeros((7, 2)))
    finally:
        del ctrl.step_quantities
    assert calls == [(7, 4)]  # ONE batched prediction for all agents
    np.testing.assert_allclose(filt.last_prediction, xs, atol=1e-12)
    np.testing.assert_allclose(filt.last_bound, e, atol=1e-12)


def test_distance_rows_closed_form():
    """Hand-built: d = (0.3, 0.4), R = 0.2, B = [[1, 0], [0, 2]], pi = (1, 1), alpha = 0.5."""
    a, b, h = distance_barrier_rows(
        np.array([0.3, 0.4]), np.array([[1.0, 0.0], [0.0, 2.0]]), np.array(0.2), np.array([1.0, 1.0]), 0.5
    )
    assert h == pytest.approx(0.25 - 0.04)
    np.testing.assert_allclose(a, [0.6, 1.6])
    assert b == pytest.approx(0.6 + 1.6 - 0.5 * 0.21)


def test_pairwise_rows_match_hand_computation(ctrl):
    """Agent i's rows against every neighbour j, rebuilt from SINGLE-agent predictions with the other
    agent's predicted backup held fixed and the gradient w.r.t. agent i's own predicted position only;
    neighbours most critical first, rows that every input in U satisfies left out, then row-normalised."""
    X = np.array([[0.0, 0.0, 0.12, 0.3], [0.25, 0.05, 0.10, 2.8], [-0.1, 0.3, 0.05, -1.2]])
    alpha, d_min = 1.1, 0.16
    filt = DecentralisedCBFFilter(ctrl, 3, [], alpha=alpha, d_min=d_min)
    _, infos = filt(X, np.zeros((3, 2)))
    margin = ctrl.system.max_speed * ctrl.Ts / 2
    K = ctrl.K
    lo, hi = ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy()
    single = [ctrl.step_quantities(X[i : i + 1].copy()) for i in range(3)]
    rhos = []
    for i in range(3):
        r = single[i][2][0] + margin
        r[0] = 0.0
        rhos.append(r)
    n_dropped = 0
    for i in range(3):
        xs_i, Q_i = single[i][0][0], single[i][1][0]
        xt = torch.from_numpy(X[i : i + 1].copy())
        gmat = ctrl.system.g(xt)[0].numpy()
        ub = ctrl.backup(xt)[0].numpy()
        rows, hmin = {}, {}
        for j in (j for j in range(3) if j != i):
            xs_j = single[j][0][0]
            rows[j] = []
            hs = []
            for k in range(K + 1):
                d = xs_i[k, :2] - xs_j[k, :2]
                h = d @ d - (d_min + rhos[i][k] + rhos[j][k]) ** 2
                a = 2 * d @ Q_i[k, :2, :] @ gmat
                rhs = a @ ub - alpha * h
                hs.append(h)
                if np.where(a > 0, a * lo, a * hi).sum() >= rhs + 1e-9 * max(1.0, abs(rhs)):
                    n_dropped += 1  # every input satisfies it: left out
                    continue
                s = max(np.linalg.norm(a), filt.row_floor)
                rows[j].append((a / s, rhs / s))
            hmin[j] = min(hs)
        nbs = sorted(rows, key=lambda j: hmin[j])
        assert filt.last_neighbours[i].tolist() == nbs  # most critical neighbour first
        expect = [r for j in nbs for r in rows[j]]
        n = infos[i].extra["rows"]
        assert n == len(expect)
        G = filt._G[i, filt.n_fixed :]
        b = filt._b[i, filt.n_fixed :]
        np.testing.assert_allclose(
            G[:n], np.array([r[0] for r in expect]).reshape(-1, 2), rtol=1e-9, atol=1e-12
        )
        np.testing.assert_allclose(b[:n], [r[1] for r in expect], rtol=1e-9, atol=1e-12)
        assert np.all(G[n:] == 0) and np.all(b[n:] == -1)  # inactive rows
    assert n_dropped >= 6  # at least the k = 0 row of every pair


def test_dropping_redundant_rows_changes_nothing(ctrl):
    full = DecentralisedCBFFilter(ctrl, 6, [CircleObstacle(0.0, 0.0, 0.05)], alpha=1.1, drop_redundant=False)
    lean = DecentralisedCBFFilter(ctrl, 6, [CircleObstacle(0.0, 0.0, 0.05)], alpha=1.1)
    rng = np.random.default_rng(4)
    fewer = 0
    for seed in range(30):
        X = _states(6, seed, spread=0.5)
        U0 = rng.uniform(ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy(), (6, 2))
        Uf, inf_f = full(X, U0)
        Ul, inf_l = lean(X, U0)
        assert [i.fallback for i in inf_f] == [i.fallback for i in inf_l]
        np.testing.assert_allclose(Ul, Uf, atol=2e-5)
        fewer += sum(a.extra["rows"] < b.extra["rows"] for a, b in zip(inf_l, inf_f, strict=True))
    assert fewer > 30


def test_backup_inputs_feasible_when_joint_backup_certified(ctrl):
    """u_i = pi(x_i) satisfies every row of agent i whenever all its robust barriers are >= 0."""
    filt = DecentralisedCBFFilter(ctrl, 4, [CircleObstacle(0.0, 0.0, 0.1)], alpha=1.1)
    checked = 0
    for seed in range(60):
        X = _states(4, seed, spread=0.7)
        _, infos = filt(X, np.zeros((4, 2)))
        U_b = ctrl.backup(torch.from_numpy(X)).numpy()
        for i, info in enumerate(infos):
            if info.min_robust_h >= 0:
                assert np.all(filt._G[i] @ U_b[i] - filt._b[i] >= -1e-9)
                assert not info.fallback
                checked += 1
    assert checked > 40


def test_one_agent_equals_single_agent_filter(ctrl):
    obs = [CircleObstacle(0.5, 0.0, 0.05)]
    single = RobustCBFFilter(ctrl, obs, alpha=2.0)
    multi = DecentralisedCBFFilter(ctrl, 1, obs, alpha=2.0)
    for x in _states(40, 3, spread=0.4):
        u0 = np.array([0.05, 0.3])
        u, info = single(x, u0)
        U, infos = multi(x[None], u0[None])
        np.testing.assert_allclose(U[0], u, atol=1e-12)
        assert infos[0].fallback == info.fallback
        np.testing.assert_allclose(multi._G[0], single._G, atol=1e-14)


def test_unused_neighbour_slots_do_not_change_the_solution(ctrl):
    """The same problem in a bigger fixed-size QP (inactive rows 0 u >= -1) gives the same input."""
    X = _states(3, 11, spread=0.25)
    U0 = np.array([[0.1, -1.0], [0.05, 2.0], [-0.02, 0.0]])
    a = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1, prune=False)
    Ua, ia = a(X, U0)
    G, b = a._G.copy(), a._b.copy()
    big = a.qps[2]
    pad = 5 * (ctrl.K + 1)
    from kcbf.safety.qp import CBFQP

    q = CBFQP(2, big.n_constraints + pad, ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy())
    for i in range(3):
        if ia[i].fallback:
            continue
        Gp = np.vstack([G[i], np.zeros((pad, 2))])
        bp = np.concatenate([b[i], -np.ones(pad)])
        r = q.solve(Gp, bp, U0[i])
        u = np.clip(r.u, ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy())
        np.testing.assert_allclose(u, Ua[i], atol=1e-5)  # interior-point accuracy at the box


# ---- pruning --------------------------------------------------------------------------------------------
def test_pruned_neighbour_changes_nothing(ctrl):
    X = _states(3, 5, spread=0.2)
    far = np.array([[3.0, 3.0, 0.1, 0.0]])
    U0 = np.array([[0.1, 0.5], [0.0, -1.0], [0.05, 0.0]])
    f3 = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1)
    f4 = DecentralisedCBFFilter(ctrl, 4, [], alpha=1.1)
    U3, _ = f3(X, U0)
    U4, infos = f4(np.vstack([X, far]), np.vstack([U0, [[0.0, 0.0]]]))
    np.testing.assert_allclose(U4[:3], U3, atol=1e-9)
    assert all(info.extra["pruned"] >= 1 for info in infos[:3]) and infos[3].extra["neighbours"] == 0


def test_prune_distance_rule(ctrl):
    """Just beyond the pruning distance a pair is left out, just inside it is kept; and a left-out pair
    cannot come within d_min over one control period with ANY inputs followed by both true backups."""
    f = DecentralisedCBFFilter(ctrl, 2, [], alpha=1.1)
    x = np.array([[0.0, 0.0, 0.15, 0.0]])
    e = ctrl.step_quantities(x)[2][0]
    rho_max = float((e + f.sample_margin)[1:].max())
    R = float(f.prune_distance(np.array([rho_max, rho_max]))[0, 1])
    assert R == pytest.approx(f.d_min + 2 * ctrl.system.max_speed * (ctrl.K + 1) * ctrl.Ts + 4 * rho_max)
    for gap, kept in ((R + 1e-3, 0), (R - 1e-3, 1)):
        X = np.array([[0.0, 0.0, 0.15, 0.0], [gap, 0.0, 0.15, np.pi]])  # head-on at full speed
        _, infos = f(X, np.zeros((2, 2)))
        assert infos[0].extra["neighbours"] == kept and infos[1].extra["neighbours"] == kept
    rng = np.random.default_rng(0)
    sysm, n_inner, B = ctrl.system, round(ctrl.Ts / ctrl.ts), 500
    X = np.zeros((B, 2, 4))
    X[:, 1, 0] = R + 1e-3
    X[:, :, 2] = rng.uniform(0, 0.15, (B, 2))
    X[:, :, 3] = rng.uniform(-np.pi, np.pi, (B, 2))
    xt = torch.from_numpy(X.reshape(-1, 4))
    u = torch.from_numpy(rng.uniform(sysm.u_min.numpy(), sysm.u_max.numpy(), (2 * B, 2)))
    path = [xt]
    for _ in range(n_inner):  # one period, any inputs
        xt = sysm.step(xt, u, ctrl.ts)
        path.append(xt)
    tr = rollout(sysm, ctrl.backup, xt, ctrl.ts, ctrl.ts, ctrl.K * n_inner + 1)  # then the true backups
    p = torch.cat([torch.stack(path, 1), tr], 1)[..., :2].reshape(B, 2, -1, 2)
    worst = float((p[:, 0] - p[:, 1]).norm(dim=-1).min())
    assert worst > f.d_min


def test_max_neighbours_overflow_falls_back(ctrl):
    X = np.array([[0.0, 0.0, 0.05, 0.0], [0.3, 0.0, 0.05, np.pi], [0.0, 0.3, 0.05, -np.pi / 2]])
    f = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1, max_neighbours=1, drop_redundant=False)
    U, infos = f(X, np.zeros((3, 2)))
    assert infos[0].fallback and "max_neighbours" in infos[0].reason
    np.testing.assert_allclose(U[0], ctrl.backup(torch.from_numpy(X[:1]))[0].numpy())
    _, infos = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1, max_neighbours=1)(X, np.zeros((3, 2)))
    assert not infos[0].fallback and infos[0].extra["rows"] <= ctrl.K + 1  # the rows that matter fit
    assert slot_sizes(1) == [0, 1] and slot_sizes(6) == [0, 1, 2, 4, 6] and slot_sizes(0) == [0]


# ---- bad input ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "X,U0,match",
    [
        (np.zeros((4, 4)), np.zeros((3, 2)), "X"),
        (np.zeros((3, 3)), np.zeros((3, 2)), "X"),
        (np.zeros((3, 4), dtype=np.float32), np.zeros((3, 2)), "X"),
        (
            np.array([[0, 0, 0.1, 0], [1, 1, np.nan, 0], [2, 2, 0, 0]], dtype=np.float64),
            np.zeros((3, 2)),
            "X",
        ),
        (np.zeros(4), np.zeros((3, 2)), "X"),
        (np.c_[np.arange(3.0), np.zeros((3, 3))], np.zeros((3, 3)), "U0"),
        (np.c_[np.arange(3.0), np.zeros((3, 3))], np.zeros(2), "U0"),
        (np.c_[np.arange(3.0), np.zeros((3, 3))], np.array([[0, 0], [np.inf, 0], [0, 0]]), "U0"),
    ],
)
def test_bad_input_names_the_argument(ctrl, X, U0, match):
    f = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1)
    with pytest.raises(ValueError, match=rf"^{match}:"):
        f(X, U0)


def test_bad_construction(ctrl):
    for kw, key in (
        ({"n_agents": 0}, "n_agents"),
        ({"alpha": -1.0}, "alpha"),
        ({"d_min": 0.0}, "d_min"),
        ({"max_neighbours": -1}, "max_neighbours"),
        ({"travel_bound": -1.0}, "travel_bound"),
        ({"ood": "ignore"}, "ood"),
    ):
        args = {"n_agents": 3, **kw}
        with pytest.raises(ValueError, match=key):
            DecentralisedCBFFilter(ctrl, **args)
    with pytest.raises(ValueError, match="n_agents"):
        swap_layout(0, 0.8)
    with pytest.raises(ValueError, match="radius"):
        swap_layout(5, -1.0)
    with pytest.raises(ValueError, match="legacies"):
        run_swarm_episode(ctrl.system, np.zeros((2, 4)), [], None)
    with pytest.raises(ValueError, match="scenario.legacy"):
        make_swap_legacies(ctrl.system, *swap_layout(3, 0.8), detour_afterr=2.0)


def test_out_of_region_neighbour_is_not_ignored(ctrl):
    """A neighbour whose bound is +inf (|v| > v_max) cannot be certified: nearby agents apply the backup."""
    X = np.array([[0.0, 0.0, 0.1, 0.0], [0.4, 0.0, 0.3, np.pi], [5.0, 5.0, 0.1, 0.0]])
    U, infos = DecentralisedCBFFilter(ctrl, 3, [], alpha=1.1)(X, np.zeros((3, 2)))
    assert infos[1].fallback and "certified region" in infos[1].reason
    assert infos[0].fallback and "neighbour 1" in infos[0].reason
    assert not infos[2].fallback  # far away: pruned, unaffected
    assert np.all(np.isfinite(U))


# ---- layout, episodes, metrics --------------------------------------------------------------------------
def test_swap_layout():
    starts, goals = swap_layout(5, 0.8)
    np.testing.assert_allclose(starts[0], [0.8, 0.0, 0.0, -np.pi], atol=1e-12)
    np.testing.assert_allclose(goals, -starts[:, :2], atol=1e-12)  # antipodal through the centre
    np.testing.assert_allclose(np.linalg.norm(starts[:, :2], axis=1), 0.8)
    s10, g10 = swap_layout(10, 0.8)  # even N: goals halfway between starts, never another robot's start
    D = np.linalg.norm(g10[:, None] - s10[None, :, :2], axis=-1)
    assert D.min() > 0.16 + 0.05
    a, _ = swap_layout(5, 0.8, position_noise=0.03, heading_noise=0.1, rng=np.random.default_rng(1))
    b, _ = swap_layout(5, 0.8, position_noise=0.03, heading_noise=0.1, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert 0 < np.abs(a[:, :2] - starts[:, :2]).max() <= 0.03


class _Stuck:
    """A legacy controller that never moves: the deadlock detector must fire."""

    phase = 0
    goal = target = np.array([1.0, 0.0])
    reached_goal_at = returned_at = None

    def __call__(self, x, t):
        return np.zeros(2)


def test_deadlock_detection(ctrl):
    roll = run_swarm_episode(
        ctrl.system,
        np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]),
        [_Stuck(), _Stuck()],
        None,
        duration=30.0,
        deadlock_time=5.0,
    )
    assert roll.stopped == "deadlock" and roll.deadlock_at == pytest.approx(5.0) and roll.stalled.all()
    m = swarm_metrics(roll, [], [_Stuck(), _Stuck()])
    assert m["deadlock"] and m["deadlocked_robots"] == [0, 1] and m["completion_rate"] == 0.0


def test_short_five_robot_swap_has_no_collision(ckpt):
    cfg = small_cfg("experiment=dubins_swarm", f"checkpoint={ckpt}", "scenario.duration=14")
    ctrl = load_controller(ckpt)
    ep = pipeline.episode(cfg, ctrl)
    roll, m = ep.rollout, ep.metrics
    assert roll.x.shape == (141, 5, 4) and roll.predictions.shape == (140, 5, ctrl.K + 1, 4)
    assert m["collisions"] == 0 and m["min_pairwise_distance_m"] >= 0.16
    assert m["neighbours_max"] >= 2  # they did meet in the centre
    assert m["control_step_ms_median"] > 0 and m["per_agent_ms_median"] == pytest.approx(
        m["control_step_ms_median"] / 5
    )


def test_obstacle_swap_and_metrics(ckpt):
    cfg = small_cfg("experiment=dubins_swarm_obstacle", f"checkpoint={ckpt}", "scenario.duration=14")
    ctrl = load_controller(ckpt)
    ep = pipeline.episode(cfg, ctrl)
    m = ep.metrics
    np.testing.assert_array_equal(ep.arrays["obstacles"], [[-0.3, 0.1, 0.2]])
    assert cfg.filter.alpha == 1.25 and m["alpha"] == 1.25
    assert m["collisions"] == 0 and m["min_obstacle_distance_m"] > 0 and m["min_pairwise_distance_m"] >= 0.16
    raw = pipeline.episode(cfg, ctrl, filtered=False).metrics
    assert raw["collisions_robot_obstacle"] >= 1 and raw["collisions_robot_robot"] >= 1


def test_evaluate_swarm_trains_when_no_checkpoint_and_writes_outputs(tmp_path):
    cfg = small_cfg("experiment=dubins_swarm", "scenario.n_agents=3", "scenario.duration=4", "mc.episodes=1")
    m = pipeline.evaluate(cfg, tmp_path)
    assert (tmp_path / "train" / "controller.pt").exists() and m["checkpoint"].endswith("controller.pt")
    for f in ("metrics.json", "rollout.npz", "paths.png", "swap.gif"):
        assert (tmp_path / f).stat().st_size > 1000, f
    r = np.load(tmp_path / "rollout.npz")
    assert r["x"].shape == (41, 3, 4) and r["goals"].shape == (3, 2)
    assert json.loads((tmp_path / "metrics.json").read_text())["n_agents"] == 3


def test_monte_carlo_small(ckpt, tmp_path):
    cfg = small_cfg("experiment=dubins_swarm", f"checkpoint={ckpt}", "scenario.duration=12")
    s = pipeline.monte_carlo(cfg, tmp_path, episodes=2)
    assert s["episodes"] == 2 and s["collision_rate"] == 0.0
    assert set(s["min_pairwise_distance_m"]) == {"min", "p5", "median", "max"}
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[1])["seed"] == [0, 1]
    assert json.loads(lines[0])["min_pairwise_distance_m"] != json.loads(lines[1])["min_pairwise_distance_m"]
    for f in ("summary.json", "summary.md", "min_distance_hist.png", "worst_paths.png"):
        assert (tmp_path / f).exists(), f
    # Monte Carlo over any scenario: the single robot's start perturbed too
    one = pipeline.monte_carlo(
        small_cfg("experiment=dubins_obstacle", f"checkpoint={ckpt}"), tmp_path / "one", episodes=2
    )
    assert one["episodes"] == 2 and one["collision_rate"] == 0.0 and "min_obstacle_distance_m" in one
    rows = [json.loads(x) for x in (tmp_path / "one" / "episodes.jsonl").read_text().splitlines()]
    assert rows[0]["min_obstacle_distance_m"] != rows[1]["min_obstacle_distance_m"]


# ---- Monte Carlo: the safety report (slow) --------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ["experiment=dubins_swarm"],
        ["experiment=dubins_swarm_obstacle"],
        ["experiment=dubins_swarm", "scenario.n_agents=10"],
    ],
)
def test_monte_carlo_zero_collisions(ckpt, tmp_path, overrides):
    s = pipeline.monte_carlo(small_cfg(*overrides, f"checkpoint={ckpt}"), tmp_path, episodes=50)
    assert s["collision_episodes"] == 0 and s["min_pairwise_distance_m"]["min"] >= 0.16
    if s["min_obstacle_distance_m"]:
        assert s["min_obstacle_distance_m"]["min"] >= 0.0


def test_legacy_keep_right_detour_only_when_blocked():
    from kcbf.legacy import GoToGoalAndReturn
    from kcbf.systems import DubinsCar

    car = DubinsCar()  # u in [-0.1, 0.1] x [-pi, pi], v_max 0.15
    x = np.array([0.0, 0.0, 0.0, 0.0])  # stopped, facing the goal: a filter holds it there
    greedy = GoToGoalAndReturn([1.0, 0.0], car, x)
    lg = GoToGoalAndReturn([1.0, 0.0], car, x, detour_after=1.0, detour_time=2.0, detour_angle=2.0)
    for t in np.arange(0, 1.0, 0.1):
        np.testing.assert_allclose(lg(t, x), greedy(t, x))
    u = lg(1.0, x)  # 1 s without progress, below blocked_speed: aim 2 rad to the right
    assert u[1] == pytest.approx(-np.pi) and lg.detours == 1
    assert lg(2.9, x)[1] == pytest.approx(-np.pi)
    np.testing.assert_allclose(lg(3.0, x), greedy(3.0, x))  # detour over
    moving = GoToGoalAndReturn([1.0, 0.0], car, x, detour_after=1.0)
    xm = np.array([0.0, 0.0, 0.1, np.pi / 2])  # not progressing but moving: no detour
    for t in np.arange(0, 3.0, 0.1):
        moving(t, xm)
    assert moving.detours == 0
