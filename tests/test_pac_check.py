"""`bound.pac_check` (kcbf/bounds/pac_check.py): the scenario approach on a whole bound as built.

A small quadrotor controller near the ground (ground effect on, K = 10, the landing's groups xy / z with
one-sided z parts, a first-order term with the true sensitivities at its anchors, constant gains) is checked
on a box near the pad. Against scipy's DOP853 (`_helpers.dop853_backup`, independent of kcbf's simulator):
the scale found is the least that covers the samples (0.2% less misses some, 0.2% more covers all), and the
kept bound covers fresh states of the same box at the promised rate. Then the per-state kind (pac inside the
box, the bound's own kind elsewhere), the checkpoint round trip and the refusals, the landing filter's
per-agent kind and `filter.require=pac`, the config's refusals, and the pipeline on the Dubins car (certified
gains: the check must need no more than scale 1). float64 throughout."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from _helpers import dop853_backup, small_cfg

from kcbf import load_controller
from kcbf.backup import HoverPD
from kcbf.bounds.error_bound import ErrorBound
from kcbf.bounds.pac import sample_uniform, scenario_sample_size
from kcbf.bounds.pac_check import check_options, checked_bound, covers, pac_check_controller, scaled_bound
from kcbf.data.landing import rollout_np
from kcbf.dictionaries import quadrotor_dictionary
from kcbf.export import CheckpointError, Controller, read_checkpoint, save_checkpoint
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.koopman.frame import YawFrameModel
from kcbf.pipeline.checks import check_config
from kcbf.safety.filter import RobustCBFFilter
from kcbf.safety.landing import KoopmanPredictor, LandingCBFFilter
from kcbf.safety.multi_agent import DecentralisedCBFFilter
from kcbf.systems import Quadrotor

TS, TS_INNER, K = 0.01, 1e-3, 10
EPS, BETA = 0.05, 1e-3  # N = 135: small enough for a unit test, the same code as 1e-3 / 1e-6
HOVER = Quadrotor().hover_speed
BOX = {0: [-0.03, 0.03], 1: [-0.03, 0.03], 2: [0.06, 0.12], 3: [-0.03, 0.03], 4: [-0.03, 0.03],
       5: [-0.03, 0.03], 6: [-0.05, 0.05], 7: [-0.05, 0.05], 8: [-0.3, 0.0], 9: [-0.05, 0.05],
       10: [-0.05, 0.05], 11: [-0.05, 0.05], **{j: [0.9 * HOVER, HOVER] for j in range(12, 16)}}
LO, HI = (np.array([BOX[j][i] for j in range(16)]) for i in (0, 1))


def _starts(rng, B, lo=LO, hi=HI, widen=2.0):
    """States around the box (each side `widen` x its half-width about the centre)."""
    mid, half = (lo + hi) / 2, widen * (hi - lo) / 2
    x = rng.uniform(mid - half, mid + half, (B, 16))
    x[:, 2] = np.maximum(x[:, 2], 0.045)
    return x


@pytest.fixture(scope="module")
def world():
    system = Quadrotor(ground_effect=True)
    return system, HoverPD(system, land_altitude=None)


@pytest.fixture(scope="module")
def ctrl(world):
    """EDMD of the 47 functions on 150 backups near the pad (yaw frame); the bound's anchors are 300 more
    backups there, 60 of them with their true sensitivities (first-order term), constant gains and remainder
    constants chosen too small (the check must scale them up: ~3x)."""
    system, backup = world
    rng = np.random.default_rng(0)
    tr = rollout_np(system, backup, _starts(rng, 150), TS_INNER, TS, K + 1)
    d = quadrotor_dictionary(47)
    Z, Zp = d.forward_np(tr[:, :-1].reshape(-1, 16)), d.forward_np(tr[:, 1:].reshape(-1, 16))
    A = fit_edmd(Z, Zp, ridge=1e-6, fixed_rows={0: np.eye(47)[0]})
    model = YawFrameModel(KoopmanModel(d, torch.from_numpy(A), K))
    win = rollout_np(system, backup, _starts(rng, 300), TS_INNER, TS, K + 1)
    sym = system.symmetry("position_xy")
    c = len(sym.distance_coords)
    gains = np.full((K + 1, c), 0.002)
    idx = np.arange(60)
    S = backup.flow_sensitivity_np(win[idx, 0], TS_INNER, TS, K, scheme="richardson")[1]
    S = S[:, :, list(sym.components)][..., list(sym.distance_coords)]
    fo = {"index": idx, "S": S.astype(np.float32), "M": np.full(K + 1, 5.0), "weights": gains[-1].copy()}
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win), gains, np.zeros(K + 1), False,
                       backup.certified_region, groups={"xy": [0, 1], "z": [2]}, first_order=fo,
                       kind="estimated", assumptions={"model": "the test's"})
    return Controller(system, backup, model, bound, TS, TS_INNER)


@pytest.fixture(scope="module")
def checked(ctrl):
    res = pac_check_controller(ctrl, {"box": BOX, "eps": EPS, "beta": BETA, "seed": 11})
    return res, checked_bound(ctrl.bound, res)


def _truth(world, X):
    system, backup = world
    return dop853_backup(system, backup, X, K, TS, TS_INNER)[..., :3]


def _covered(ctrl, bound, X, future):
    xs = ctrl.step_quantities(X)[0]
    return covers(bound, X, xs, ctrl.certified_region_np(X), future, tol=1e-9)  # DOP853 vs the step: ~1e-10


def test_the_scale_is_the_least_that_covers_the_samples(ctrl, checked, world):
    res, _ = checked
    a = res["assumptions"]
    assert a["n_samples"] == scenario_sample_size(EPS, BETA) == 135
    assert res["scale"] == res["needed"] == a["needed"] > 1.5  # too small as built: scaled up
    X = sample_uniform(LO, HI, a["n_samples"], 11)  # the samples the check drew
    fut = _truth(world, X)
    c = res["needed"]
    assert _covered(ctrl, scaled_bound(ctrl.bound, c * 1.002), X, fut).all()
    assert not _covered(ctrl, scaled_bound(ctrl.bound, c * 0.998), X, fut).all()  # 0.2% less misses one
    assert not _covered(ctrl, scaled_bound(ctrl.bound, c * 0.8), X, fut).all()


def test_the_kept_bound_covers_fresh_states_of_the_box(ctrl, checked, world):
    """PAC: a fresh state of the box is missed with probability <= eps (confidence 1 - beta); 300 states
    (the expected miss rate of the maximum of 135 scores is ~1 / 136)."""
    res, kept = checked
    X = sample_uniform(LO, HI, 300, 12345)
    fut = _truth(world, X)
    at_needed = scaled_bound(ctrl.bound, res["needed"])
    assert 1 - _covered(ctrl, at_needed, X, fut).mean() <= EPS
    assert _covered(ctrl, kept, X, fut).mean() >= _covered(ctrl, at_needed, X, fut).mean()


def test_scaling_touches_only_the_worst_case_terms(ctrl, checked):
    X = sample_uniform(LO, HI, 40, 3)
    xs = ctrl.step_quantities(X)[0]
    reg = ctrl.certified_region_np(X)
    e0, i0 = ctrl.bound.evaluate_np(X, xs, reg)
    e1, i1 = scaled_bound(ctrl.bound, 1.0).evaluate_np(X, xs, reg)
    e2, i2 = scaled_bound(ctrl.bound, 3.0).evaluate_np(X, xs, reg)
    np.testing.assert_array_equal(e1, e0)
    assert (e2 >= e0).all() and (e2 > e0)[:, 1:].any()
    for g in i0["parts"]:
        np.testing.assert_array_equal(i1["parts"][g], i0["parts"][g])
        assert (i2["parts"][g] >= i0["parts"][g]).all()
    zero = scaled_bound(ctrl.bound, 0.0)  # only the exact terms: the nearest candidates' model error
    assert np.isfinite(zero.evaluate_np(X, xs, reg)[0]).all()
    res, kept = checked
    ek = kept.evaluate_np(X, xs, reg)[0]
    np.testing.assert_array_equal(ek, scaled_bound(ctrl.bound, res["scale"]).evaluate_np(X, xs, reg)[0])


def test_the_kind_is_pac_inside_the_box_only(ctrl, checked):
    _, kept = checked
    assert ctrl.bound.best_kind == ctrl.bound.kind == "estimated" and kept.kind == "estimated"
    assert kept.best_kind == "pac"
    X = sample_uniform(LO, HI, 5, 4)
    out = X.copy()
    out[0, 2], out[1, 12], out[2, 0] = 0.5, 300.0, np.nan
    assert kept.kinds_np(X) == ["pac"] * 5
    assert kept.kinds_np(out) == ["estimated"] * 3 + ["pac"] * 2
    assert ctrl.bound.kinds_np(X) == ["estimated"] * 5


def test_the_checkpoint_keeps_the_check_and_refuses_a_broken_record(ctrl, checked, tmp_path):
    _, kept = checked
    c2 = Controller(ctrl.system, ctrl.backup, ctrl.model, kept, TS, TS_INNER)
    path = c2.save(tmp_path / "pac_check.pt")
    back = load_controller(path)
    assert back.bound.assumptions["pac_check"] == kept.assumptions["pac_check"]
    for i in range(2):
        np.testing.assert_array_equal(back.bound.pac_box[i], kept.pac_box[i])
    X = sample_uniform(LO, HI, 6, 5)
    X[0, 2] = 0.5
    assert back.bound.kinds_np(X) == kept.kinds_np(X)
    np.testing.assert_array_equal(back.step_quantities(X)[2], c2.step_quantities(X)[2])
    for edit, field in [
        (lambda b: b["assumptions"]["pac_check"].update(n_samples=20), r"pac_check\.n_samples: 20 samples"),
        (lambda b: b["assumptions"].pop("pac_check"), r"bound\.assumptions\.pac_check: a bound with a pac"),
        (lambda b: b.update(pac_box=b["pac_box"][:, :3]), r"bound\.pac_box: expected shape"),
    ]:
        p = read_checkpoint(path)
        edit(p["bound"])
        with pytest.raises(CheckpointError, match=field):
            load_controller(save_checkpoint(p, tmp_path / "edited.pt"))


def test_the_landing_filter_reports_the_kind_per_agent_and_requires_it(ctrl, checked, world):
    system, backup = world
    _, kept = checked
    c2 = Controller(system, backup, ctrl.model, kept, TS, TS_INNER)
    pred = KoopmanPredictor(c2, "sound")
    assert pred.certificate_kind == "estimated" and pred.best_kind == "pac"
    inside = sample_uniform(LO, HI, 2, 6)
    outside = inside.copy()
    outside[1, 2] = 0.5
    hover = np.tile(backup.pi_np(inside[:1]), (2, 1))
    kw = dict(ground={"z0": 0.04, "curvature": 5.0}, d_min=0.01)
    for X, kinds in ((inside, ["pac", "pac"]), (outside, ["estimated", "estimated"])):  # pair rows: weakest
        _, infos = LandingCBFFilter(pred, system, backup, 2, **kw)(X, hover)
        assert [i.certificate for i in infos] == kinds
        _, infos = LandingCBFFilter(pred, system, backup, 2, require="pac", **kw)(X, hover)
        unmet = [i.fallback and "filter.require=pac" in i.reason for i in infos]
        assert unmet == [k != "pac" for k in kinds]
    _, infos = LandingCBFFilter(pred, system, backup, 1, require="pac", **kw)(outside[1:], hover[:1])
    assert infos[0].fallback and "filter.require=pac" in infos[0].reason
    f = LandingCBFFilter(pred, system, backup, 1, require="certified", **kw)  # met nowhere: every step
    _, infos = f(inside[:1], hover[:1])
    assert infos[0].fallback and "filter.require=certified" in infos[0].reason


@pytest.mark.parametrize("value, key", [
    ("{eps: 1.5}", r"bound\.pac_check\.eps: must lie in \(0, 1\)"),
    ("{samples: 100}", r"bound\.pac_check\.samples: must be null or >= 13809"),
    ("{sample: 100}", r"bound\.pac_check\.sample: unknown option"),
    ("{box: {2: [0.1]}}", r"bound\.pac_check\.box\.2: must be \[lo, hi\]"),
    ("{box: {2: [0.2, 0.1]}}", r"bound\.pac_check\.box\.2: must be \[lo, hi\] with lo <= hi"),
    ("{chunk: 0}", r"bound\.pac_check\.chunk: must be >= 1"),
    ("{box: {2: [0, 1]}, boxes: [{2: [0, 1]}]}", r"bound\.pac_check\.boxes: give box \(one\) or boxes"),
    ("{boxes: []}", r"bound\.pac_check\.boxes: must be a non-empty list"),
    ("{boxes: [{2: [0, 1]}, {2: [1, 0]}]}",
     r"bound\.pac_check\.boxes\.1\.2: must be \[lo, hi\] with lo <= hi"),
])
def test_pac_check_options_are_refused_naming_the_key(value, key):
    with pytest.raises(ValueError, match=key):
        check_config(small_cfg(f"bound.pac_check={value}"))


def test_a_box_coordinate_beyond_the_state_is_refused():
    with pytest.raises(ValueError, match=r"bound\.pac_check\.box\.9: not a state coordinate \(0\.\.3\)"):
        check_options({"box": {9: [0, 1]}}, n=4)


def test_the_pipeline_checks_a_certified_bound_at_scale_one(tmp_path):
    """Dubins, hand-derived certified gains: on states uniform on the anchors' box (speed in the region),
    the check needs at most scale 1 (else the certificate or the check is wrong), keeps the bound as it is,
    and the kind stays certified everywhere."""
    path, m = _train(tmp_path)
    ctrl = load_controller(path)
    rec = ctrl.bound.assumptions["pac_check"]
    assert rec["n_samples"] == 90 and rec["needed"] <= 1.0 + 1e-3 and rec["scale"] == 1.0
    assert ctrl.bound.kind == ctrl.bound.best_kind == "certified"
    assert ctrl.bound.kinds_np(np.zeros((2, 4))) == ["certified"] * 2
    assert m["certificate"] == "certified"


def _train(tmp_path):
    from _helpers import train_small

    return train_small(tmp_path / "train", "data.n_trajectories=40", "bound.prop2=false",
                       "bound.pac_check={box: {2: [0.0, 0.15]}, eps: 0.05, beta: 0.01}")


@pytest.fixture(scope="module")
def dubins_estimated(tmp_path_factory):
    """A small Dubins controller with estimated gains, its bound checked on speeds 0.05-0.1 m/s."""
    from _helpers import train_small

    path, _ = train_small(tmp_path_factory.mktemp("pac_dubins"), "data.n_trajectories=40",
                          "bound.prop2=false", "bound.gains=estimated",
                          "bound.pac_check={box: {2: [0.05, 0.1]}, eps: 0.05, beta: 0.01}")
    return load_controller(path)


def test_the_planar_filters_decide_the_kind_per_step(dubins_estimated):
    """RobustCBFFilter and DecentralisedCBFFilter: pac at a speed inside the checked box, estimated outside;
    filter.require=pac falls back outside only; a swarm agent takes the weakest of its kept neighbours'."""
    ctrl = dubins_estimated
    assert ctrl.bound.kind == "estimated" and ctrl.bound.best_kind == "pac"
    inside, outside = np.array([-0.5, 0.0, 0.08, 0.0]), np.array([-0.5, 0.0, 0.12, 0.0])
    u0 = np.array([0.05, 0.0])
    for require in (None, "pac"):
        f = RobustCBFFilter(ctrl, [[0.6, 0.0, 0.1]], require=require)
        _, a = f(inside, u0)
        _, b = f(outside, u0)
        assert (a.certificate, b.certificate) == ("pac", "estimated")
        assert not a.fallback
        assert b.fallback == (require == "pac")
        assert require is None or "require=pac: the certificate at this step is 'estimated'" in b.reason
    far = np.array([[-0.5, 0.0, 0.08, 0.0], [0.5, 0.8, 0.08, 3.1]])  # apart: no pair rows
    near = np.array([[-0.5, 0.0, 0.08, 0.0], [-0.3, 0.0, 0.12, 3.1]])  # facing each other, 0.2 m
    U0 = np.tile(u0, (2, 1))
    f = DecentralisedCBFFilter(ctrl, 2, require="pac")
    _, infos = f(far, U0)
    assert [i.certificate for i in infos] == ["pac", "pac"] and not any(i.fallback for i in infos)
    _, infos = f(near, U0)
    assert [i.certificate for i in infos] == ["estimated", "estimated"]
    assert all(i.fallback and "filter.require=pac" in i.reason for i in infos)
    _, infos = DecentralisedCBFFilter(ctrl, 2, require="certified")(far, U0)  # met nowhere: every agent
    assert all(i.fallback and "filter.require=certified" in i.reason for i in infos)


def test_episode_metrics_count_the_steps_of_each_kind(dubins_estimated):
    """metrics.json of a planar episode: certificate_steps_<kind> per control step, summing to the steps; a
    robot braking from 0.12 m/s through the checked speeds 0.05-0.1 m/s gets both kinds."""
    from kcbf.eval.metrics import episode_metrics
    from kcbf.safety.barriers import CircleObstacle
    from kcbf.sim.closed_loop import run_episode

    ctrl = dubins_estimated
    filt = RobustCBFFilter(ctrl, [[2.0, 2.0, 0.1]])
    roll = run_episode(ctrl.system, np.array([-0.5, 0.0, 0.12, 0.0]), lambda t, x: np.array([-0.02, 0.0]),
                       filt, duration=3.0, dt=0.1, ts=0.02)
    m = episode_metrics(roll, [CircleObstacle(2.0, 2.0, 0.1)])
    want = Counter(i.certificate for i in roll.infos)
    assert set(want) == {"pac", "estimated"}
    assert {k: m[f"certificate_steps_{k}"] for k in want} == dict(want)
    assert sum(want.values()) == m["n_steps"] == 30
    inside = (roll.x[:-1, 0, 2] >= 0.05) & (roll.x[:-1, 0, 2] <= 0.1)
    assert [i.certificate == "pac" for i in roll.infos] == inside.tolist()


def test_several_boxes_each_hold_at_the_kept_scale_and_survive_the_checkpoint(ctrl, checked, world, tmp_path):
    """bound.pac_check.boxes: one check per box (box i draws with seed + i), the bound kept at the largest
    scale any box needs; pac inside either box, the bound's kind between them; one record per box in the
    checkpoint, each validated on load."""
    one, _ = checked
    box2 = {**BOX, 2: [0.15, 0.2]}
    res = pac_check_controller(ctrl, {"boxes": [BOX, box2], "eps": EPS, "beta": BETA, "seed": 11})
    a = res["assumptions"]
    c0, c1 = a["checks"]
    assert c0["needed"] == one["needed"] and c0["seed"] == 11 and c1["seed"] == 12  # box 0: the same draw
    assert res["needed"] == a["needed"] == max(c0["needed"], c1["needed"]) and res["scale"] >= 1
    assert a["confidence_all"] == pytest.approx(1 - 2 * BETA) and a["n_samples"] == 135
    kept = checked_bound(ctrl.bound, res)
    lo2, hi2 = np.array(LO), np.array(HI)
    lo2[2], hi2[2] = 0.15, 0.2
    X2 = sample_uniform(lo2, hi2, 135, 12)  # box 1's samples: covered at the kept scale, by DOP853 too
    assert _covered(ctrl, kept, X2, _truth(world, X2)).all()
    X = sample_uniform(LO, HI, 4, 8)
    X[1, 2], X[2, 2], X[3, 2] = 0.17, 0.13, 0.5  # box 1, between the boxes, above both
    assert kept.kinds_np(X) == ["pac", "pac", "estimated", "estimated"]
    c2 = Controller(ctrl.system, ctrl.backup, ctrl.model, kept, TS, TS_INNER)
    path = c2.save(tmp_path / "two_boxes.pt")
    back = load_controller(path)
    assert back.bound.kinds_np(X) == kept.kinds_np(X)
    assert back.bound.assumptions["pac_check"] == kept.assumptions["pac_check"]
    np.testing.assert_array_equal(back.step_quantities(X)[2], c2.step_quantities(X)[2])
    for edit, field in [
        (lambda b: b["assumptions"]["pac_check"]["checks"][1].update(n_samples=20),
         r"pac_check\.checks\.1\.n_samples: 20 samples"),
        (lambda b: b["assumptions"]["pac_check"]["checks"].pop(),
         r"pac_check\.checks: needs one record per box"),
        (lambda b: b.update(pac_box=b["pac_box"][:, :, :3]), r"bound\.pac_box: expected shape"),
    ]:
        p = read_checkpoint(path)
        edit(p["bound"])
        with pytest.raises(CheckpointError, match=field):
            load_controller(save_checkpoint(p, tmp_path / "edited.pt"))


def test_the_landing_experiment_checks_the_final_descent_and_the_corridor():
    """experiment=quadrotor_landing_pac: box 0 is the hidden final-descent states' own box (each coordinate's
    range spanned), box 1 the descent corridor above it; the config passes the checks."""
    from omegaconf import OmegaConf

    from kcbf.config import load_config
    from kcbf.pipeline.scenarios.landing import final_descent_states

    cfg = load_config(["experiment=quadrotor_landing_pac"])
    check_config(cfg)
    opts = check_options(OmegaConf.to_container(cfg.bound.pac_check), n=16)
    assert len(opts["boxes"]) == 2 and (opts["eps"], opts["beta"]) == (1e-3, 1e-6)
    (lo0, hi0), (lo1, hi1) = [[np.array([b[j][i] for j in range(16)]) for i in (0, 1)] for b in opts["boxes"]]
    X = final_descent_states(4000, seed=3, hover_speed=HOVER)  # as the train report draws them
    assert ((X >= lo0) & (X <= hi0)).all()
    span = (X.max(axis=0) - X.min(axis=0)) / (hi0 - lo0)
    assert (span > 0.98).all()  # the box is the states' range, not wider
    assert lo1[2] == lo0[2] and hi1[2] == 2.1  # the corridor: from the final descent's floor to 2.1 m
