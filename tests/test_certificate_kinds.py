"""Certificate kinds named everywhere (issue 15): the bound, the checkpoint (old ones included), every
filter's FilterInfo at every step, metrics.json and train_metrics.json; `filter.require` ordered, checked at
construction naming the key, and, unmet, the backup at every step with a reason saying what is required and
what is available; `bound.gains` and its options refused naming the key."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from _helpers import small_cfg

from kcbf import load_controller, pipeline
from kcbf.backup import BrakeAndTurn, HoverPD, LinearFeedback
from kcbf.bounds.build import build_error_bound
from kcbf.bounds.kinds import KINDS, REQUIREMENTS, require_option, satisfies, unmet_reason
from kcbf.data import collect_backup_data
from kcbf.dictionaries import dubins_dictionary
from kcbf.export import CheckpointError, Controller, read_checkpoint, save_checkpoint
from kcbf.koopman import KoopmanModel, fit_edmd
from kcbf.pipeline.checks import check_config
from kcbf.safety.filter import RobustCBFFilter
from kcbf.safety.landing import RADII, LandingCBFFilter
from kcbf.safety.multi_agent import DecentralisedCBFFilter
from kcbf.systems import DubinsCar, LinearSystem, Quadrotor, SE2Symmetry

K, TS, TS_INNER = 16, 0.1, 0.02
OBSTACLE = [[0.6, 0.0, 0.1]]
STATES = np.array([[-0.5, 0.0, 0.1, 0.0], [-0.3, 0.2, 0.05, 0.5], [0.0, -0.4, 0.12, 2.0]])


@pytest.fixture(scope="module")
def ctrls():
    """Dubins controllers whose bounds are certified (bound.gains=auto) and pac (same model and anchors)."""
    car = DubinsCar()
    policy = BrakeAndTurn(car)
    data = collect_backup_data(car, policy, [-1.6, -1.0, 0.0, 0.0], [1.6, 1.0, 0.15, 2 * math.pi], 120, 33,
                               Ts=TS, ts=TS_INNER, seed=0, progress=False)
    d = dubins_dictionary()
    X, Xp = data.pairs()
    A = fit_edmd(d.forward_np(X), d.forward_np(Xp), ridge=1e-9, increment=True, fixed_rows={0: np.eye(21)[0]})
    model = KoopmanModel(d, torch.from_numpy(A), K)
    sym = SE2Symmetry(4, (0, 1), heading=3)
    out = {}
    for g in ("auto", "pac"):
        b = build_error_bound(model, data, policy, sym, ts=TS_INNER, gains=g, prop2=False, pac={"pilot": 100})
        out[b.kind] = Controller(car, policy, model, b, TS, TS_INNER)
    return out


# ---------------------------------------------------------------------------------------- the order
def test_kinds_are_ordered_and_require_is_checked():
    assert KINDS == ("certified", "pac", "statistical", "estimated", "none")
    for i, have in enumerate(KINDS):
        for j, need in enumerate(REQUIREMENTS):
            assert satisfies(have, need) == (i <= j)
        assert satisfies(have, None)
    assert unmet_reason("pac", "pac") == "" and unmet_reason("certified", None) == ""
    msg = unmet_reason("statistical", "pac")
    assert "filter.require=pac" in msg and "'statistical'" in msg and "every step" in msg
    for bad in ("sound", "Certified", 1, True, ""):
        with pytest.raises(ValueError, match=r"filter\.require: must be null or one of certified, pac"):
            require_option(bad)


# ---------------------------------------------------------------------------------------- the filters
def test_robust_filter_reports_its_kind_at_every_step(ctrls):
    for kind, ctrl in ctrls.items():
        filt = RobustCBFFilter(ctrl, OBSTACLE)
        assert filt.certificate == kind
        for x in STATES:
            _, info = filt(x, np.array([0.05, 0.0]))
            assert info.certificate == kind and not info.fallback
        assert RobustCBFFilter(ctrl, OBSTACLE, robust=False).certificate == "none"


@pytest.mark.parametrize("kind, require, met", [("certified", "certified", True), ("pac", "certified", False),
                                                ("pac", "pac", True), ("pac", "statistical", True),
                                                ("certified", "estimated", True)])
def test_robust_filter_falls_back_at_every_step_when_require_is_unmet(ctrls, kind, require, met):
    filt = RobustCBFFilter(ctrls[kind], OBSTACLE, require=require)
    backup = ctrls[kind].backup
    for x in STATES:
        u, info = filt(x, np.array([0.05, 0.0]))
        assert info.fallback == (not met) and info.certificate == kind
        if not met:
            assert f"filter.require={require}" in info.reason and f"'{kind}'" in info.reason
            np.testing.assert_array_equal(u, np.clip(backup.pi_np(x[None])[0], *(
                b.numpy() for b in (backup.system.u_min, backup.system.u_max))))


def test_non_robust_filter_meets_no_requirement(ctrls):
    filt = RobustCBFFilter(ctrls["certified"], OBSTACLE, robust=False, require="estimated")
    _, info = filt(STATES[0], np.zeros(2))
    assert info.fallback and info.certificate == "none" and "filter.require=estimated" in info.reason


@pytest.mark.parametrize("make", [
    lambda c, r: RobustCBFFilter(c, OBSTACLE, require=r),
    lambda c, r: DecentralisedCBFFilter(c, 2, require=r),
], ids=["robust", "swarm"])
def test_an_invalid_require_is_refused_at_construction(ctrls, make):
    for bad in ("sound", "none", 3):
        with pytest.raises(ValueError, match=r"filter\.require"):
            make(ctrls["certified"], bad)


def test_swarm_filter_reports_and_requires(ctrls):
    X = STATES[:2]
    U0 = np.array([[0.05, 0.0], [0.05, 0.0]])
    _, infos = DecentralisedCBFFilter(ctrls["pac"], 2)(X, U0)
    assert [i.certificate for i in infos] == ["pac", "pac"] and not any(i.fallback for i in infos)
    filt = DecentralisedCBFFilter(ctrls["pac"], 2, require="certified")
    for _ in range(3):
        _, infos = filt(X, U0)
        assert all(i.fallback and "filter.require=certified" in i.reason and i.certificate == "pac"
                   for i in infos)
    _, infos = DecentralisedCBFFilter(ctrls["certified"], 2, require="certified")(X, U0)
    assert not any(i.fallback for i in infos)


class _Predictor:
    """A fixed landing prediction (hovering, zero sensitivity, small radii) of a stated certificate kind."""

    K, Ts = 5, 0.01

    def __init__(self, certificate_kind: str):
        self.certificate_kind = certificate_kind

    def __call__(self, X):
        N = X.shape[0]
        xs = np.repeat(X[:, None], self.K + 1, axis=1)
        radii = {g: np.full((N, self.K + 1), 0.001) for g in RADII}
        return xs, np.zeros((N, self.K + 1, 16, 16)), radii, np.ones(N, dtype=bool)


@pytest.mark.parametrize("kind, require, met", [("statistical", "statistical", True),
                                                ("statistical", "pac", False), ("none", "estimated", False),
                                                ("estimated", None, True)])
def test_landing_filter_reports_and_requires(kind, require, met):
    q = Quadrotor()
    filt = LandingCBFFilter(_Predictor(kind), q, HoverPD(q), 2, ground={"z0": 0.04, "curvature": 5.0},
                            require=require)
    X = np.zeros((2, 16))
    X[:, :3] = [[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]]
    X[:, 12:] = q.hover_speed
    U0 = np.repeat(HoverPD(q).pi_np(X[:1]), 2, axis=0)
    for _ in range(2):
        _, infos = filt(X, U0, np.array([True, True]))
        for info in infos:
            assert info.certificate == kind
            assert (not met) == ("filter.require" in info.reason)
            assert info.fallback or met
    _, infos = filt(X, U0, np.array([False, True]))
    assert infos[0].status == "inactive" and infos[0].certificate == kind


def test_landing_filter_refuses_an_invalid_require():
    q = Quadrotor()
    with pytest.raises(ValueError, match=r"filter\.require"):
        LandingCBFFilter(_Predictor("statistical"), q, HoverPD(q), 1, ground={"z0": 0.04, "curvature": 5.0},
                         require="sound")


def test_the_koopman_predictor_names_the_kind_of_what_it_uses(ctrls):
    from kcbf.safety.landing import KoopmanPredictor

    assert KoopmanPredictor(ctrls["pac"], "sound").certificate_kind == "pac"
    assert KoopmanPredictor(ctrls["certified"], "none").certificate_kind == "none"


# ---------------------------------------------------------------------------------------- the bound
def test_a_pac_bound_is_infinite_outside_its_box(ctrls):
    """The pac statement covers the box of its distribution (v in the anchors' range): a reversing car,
    inside the policy's region |v| <= v_max, is outside it, and the filter says so."""
    ctrl = ctrls["pac"]
    assert ctrl.bound.region_box[0][2] == 0.0
    x = np.array([[0.0, 0.0, -0.05, 0.0]])
    assert ctrl.backup.certified_region_np(x)[0]
    _, _, e, info = ctrl.step_quantities(x)
    assert np.isinf(e).all() and not info["in_region"][0]
    assert torch.isinf(ctrl.error_bound(torch.from_numpy(x))).all()  # the public API's numpy path too
    _, finfo = RobustCBFFilter(ctrl, OBSTACLE)(x[0], np.zeros(2))
    assert finfo.fallback and "certified region" in finfo.reason and finfo.certificate == "pac"


def test_bound_gains_certified_without_a_proof_is_refused():
    system = LinearSystem(u_max=1.0)

    class Opaque(LinearFeedback):  # declares nothing a certifier could use; erf: unknown to the intervals
        name = "opaque"
        clipped_affine_feedback = None

        def __call__(self, x):
            return torch.erf(super().__call__(x))

    policy = Opaque(system, gain=[[1.0, 1.0]])
    data = collect_backup_data(system, policy, [-1, -1], [1, 1], 20, 18, TS, TS_INNER, seed=0, progress=False)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false",
                    "bound.gains=certified", "horizon=8")
    with pytest.raises(ValueError, match=r"bound\.gains=certified: .*declares no clipped_affine_feedback"):
        pipeline.fit_controller(cfg, system, policy, data)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", "horizon=8",
                    "bound.pac.pilot=20")
    assert pipeline.fit_controller(cfg, system, policy, data).bound.kind == "pac"  # auto: pac


def test_a_wrong_declaration_is_refused():
    """A policy that declares another feedback than it applies would certify another system."""
    system = LinearSystem(u_max=1.0)

    class Liar(LinearFeedback):
        name = "liar"

        def clipped_affine_feedback(self):
            L, l, lo, hi = super().clipped_affine_feedback()
            return 0.5 * L, l, lo, hi

    policy = Liar(system, gain=[[1.0, 1.0]])
    data = collect_backup_data(system, policy, [-1, -1], [1, 1], 20, 18, TS, TS_INNER, seed=0, progress=False)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", "horizon=8")
    with pytest.raises(ValueError, match=r"clipped_affine_feedback: pi\(x\) differs"):
        pipeline.fit_controller(cfg, system, policy, data)


@pytest.mark.parametrize("override, key", [
    ("bound.gains=proven", r"bound\.gains: must be one of auto, certified, pac, estimated"),
    ("bound.pac.eps=1.5", r"bound\.pac\.eps: must lie in \(0, 1\)"),
    ("bound.pac.beta=0", r"bound\.pac\.beta: must lie in \(0, 1\)"),
    ("bound.pac.samples=100", r"bound\.pac\.samples: must be null or >= 13809"),
    ("bound.pac.pilot=0", r"bound\.pac\.pilot: must be >= 1"),
    ("bound.region={2: [0.1]}", r"bound\.region\.2: must be \[lo, hi\]"),
])
def test_bound_options_are_refused_naming_the_key(override, key):
    with pytest.raises(ValueError, match=key):
        check_config(small_cfg(override))


# ---------------------------------------------------------------------------------------- the checkpoint
def test_the_checkpoint_records_the_kind_and_its_assumptions(ctrls, tmp_path):
    for kind, ctrl in ctrls.items():
        back = load_controller(ctrl.save(tmp_path / f"{kind}.pt"))
        assert back.bound.kind == kind and back.bound.gains_kind == kind
        assert back.bound.assumptions == ctrl.bound.assumptions
        assert back.bound.gains_certified == (kind == "certified")
        if kind == "pac":
            a = back.bound.assumptions
            assert (a["eps"], a["beta"], a["n_samples"]) == (1e-3, 1e-6, 13809)
            np.testing.assert_array_equal(back.bound.search_weights, ctrl.bound.search_weights)
            for i in range(2):
                np.testing.assert_array_equal(back.bound.region_box[i], ctrl.bound.region_box[i])
            e0 = ctrl.step_quantities(STATES)[2]
            np.testing.assert_array_equal(back.step_quantities(STATES)[2], e0)


@pytest.mark.parametrize("kind, legacy", [("certified", "certified"), ("pac", "estimated")])
def test_checkpoints_without_kinds_still_load(ctrls, tmp_path, kind, legacy):
    """Files written before kinds: no kind fields -> certified if gains_certified else estimated."""
    p = read_checkpoint(ctrls[kind].save(tmp_path / "new.pt"))
    for key in ("kind", "gains_kind", "assumptions", "region_box", "search_weights"):
        p["bound"].pop(key, None)
    old = load_controller(save_checkpoint(p, tmp_path / "old.pt"))
    assert old.bound.kind == legacy and old.bound.assumptions == {}


def _edited(ctrl, tmp_path, edit) -> str:
    p = read_checkpoint(ctrl.save(tmp_path / "src.pt"))
    edit(p["bound"])
    return save_checkpoint(p, tmp_path / "edited.pt")


@pytest.mark.parametrize("kind, edit, field", [
    ("certified", lambda b: b.update(kind="proven"), r"bound\.kind: must be one of certified, pac"),
    ("certified", lambda b: b.update(gains_kind="pac", kind="pac"),
     r"bound\.gains_certified: True contradicts"),
    ("pac", lambda b: b["assumptions"].update(n_samples=500), r"bound\.assumptions\.n_samples: 500 samples"),
    ("pac", lambda b: b["assumptions"].update(eps=0.0), r"bound\.assumptions\.eps: must lie in \(0, 1\)"),
    ("pac", lambda b: b["assumptions"].pop("beta"), r"bound\.assumptions\.beta: missing"),
    ("pac", lambda b: b.update(region_box=b["region_box"][:, :2]), r"bound\.region_box: expected shape"),
    ("pac", lambda b: b.update(search_weights=-b["search_weights"]), r"bound\.search_weights: must be"),
])
def test_a_kind_that_does_not_hold_together_is_refused(ctrls, tmp_path, kind, edit, field):
    with pytest.raises(CheckpointError, match=field):
        load_controller(_edited(ctrls[kind], tmp_path, edit))


# ---------------------------------------------------------------------------------------- metrics.json
def test_metrics_name_the_kind(ctrls, tmp_path):
    """train_metrics.json (certificate, its assumptions) and the scenarios' metrics.json (certificate_kind,
    certificate_required); with filter.require unmet every step falls back."""
    m = pipeline.train(small_cfg("data.n_trajectories=40", "bound.prop2=false"), tmp_path / "train")
    saved = json.loads((tmp_path / "train" / "train_metrics.json").read_text())
    assert m["certificate"] == saved["certificate"] == "certified"
    assert saved["certificate_assumptions"]["source"].startswith("BrakeAndTurn.flow_gain")
    pac_path = ctrls["pac"].save(tmp_path / "pac.pt")
    run = pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={pac_path}",
                                      "scenario.duration=1.5"), tmp_path / "eval")
    assert run["certificate_kind"] == "pac" and run["certificate_required"] is None
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["certificate_kind"] == "pac"
    run = pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={pac_path}",
                                      "scenario.duration=1.5", "filter.require=certified"), tmp_path / "req")
    assert run["certificate_required"] == "certified" and run["fallback_steps"] == 15
    swarm = pipeline.evaluate(small_cfg("experiment=dubins_swarm", f"checkpoint={pac_path}",
                                        "scenario.n_agents=2", "scenario.duration=1"), tmp_path / "swarm")
    assert swarm["certificate_kind"] == "pac"
    with pytest.raises(ValueError, match=r"filter\.require"):
        pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={pac_path}",
                                    "filter.require=sound"), tmp_path / "bad")
