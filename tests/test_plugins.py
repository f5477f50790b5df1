"""Your robot, not ours (issue 14): plug-ins by `_target_`, no leaking defaults, mismatches refused at start,
the method side blind to which robot it serves, and the worked example through the stock CLI."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import REPO, small_cfg

from kcbf import pipeline
from kcbf.config import load_config

EXAMPLE = REPO / "examples" / "point_mass"
PM = ["system._target_=point_mass.PointMass", "backup._target_=point_mass.Brake"]
PM_BOX = ["data.omega_lo=[-1.5,-1.0,-0.5,-0.5]", "data.omega_hi=[1.5,1.0,0.5,0.5]"]


@pytest.fixture(autouse=True)
def _example_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))


# ---- the replace-the-node rule ---------------------------------------------------------------------------
def test_a_replaced_target_does_not_inherit_the_shipped_options(caplog):
    with caplog.at_level("INFO"):
        cfg = load_config([*PM, "system.a_max=2.0"])
    assert dict(cfg.system) == {
        "_target_": "point_mass.PointMass",
        "a_max": 2.0,
    }  # v_max, r_max of Dubins gone
    assert dict(cfg.backup) == {"_target_": "point_mass.Brake"}
    assert "not passing its keys r_max, v_max" in caplog.text
    system, backup = pipeline.make_world(cfg)
    assert type(system).__name__ == "PointMass" and system.a_max == 2.0 and backup.system is system
    assert dict(load_config([]).system)["v_max"] == 0.15  # the shipped node is untouched otherwise


def test_a_box_given_on_the_command_line_is_the_users():
    assert load_config([]).data.for_system == "dubins"
    assert load_config([*PM, *PM_BOX]).data.for_system is None
    assert load_config([*PM, PM_BOX[0]]).data.for_system == "dubins"  # half a box is not a box


# ---- mismatches fail at start, naming the key, writing nothing --------------------------------------------
@pytest.mark.parametrize(
    "overrides,key",
    [
        ([*PM], r"data\.omega_lo / data\.omega_hi: this data box is written for system 'dubins'"),
        (
            [*PM, *PM_BOX, "dictionary=monomial", "dictionary.angle_coords=[3]"],
            r"dictionary\.angle_coords: \[3\] are not angle coordinates of system point_mass",
        ),
        (
            [*PM, *PM_BOX, "dictionary=handcrafted"],
            r"dictionary=handcrafted: system point_mass has no hand-crafted",
        ),
        ([*PM, *PM_BOX, "bound.symmetry=se2"], r"bound\.symmetry: unknown symmetry 'se2' for point_mass"),
        (["system._target_=point_mass.Nowhere"], r"system\._target_: cannot import 'point_mass\.Nowhere'"),
        (["system.v_max=-1"], r"system\.v_max: must be a positive"),
    ],
)
def test_training_mismatches_fail_at_start(tmp_path, overrides, key):
    run = tmp_path / "run"
    with pytest.raises(ValueError, match=key):
        pipeline.train(small_cfg(*overrides), run)
    assert not run.exists()


@pytest.fixture(scope="module")
def pm_ckpt(tmp_path_factory):
    run = tmp_path_factory.mktemp("pm") / "train"
    sys.path.insert(0, str(EXAMPLE))
    metrics = pipeline.train(small_cfg(*PM, *PM_BOX, "dictionary=monomial"), run)
    return run / "controller.pt", metrics


COURSE = [
    "scenario=obstacles",
    "scenario.obstacles=[[0.0,0.03,0.15]]",
    "scenario.start=[-1.0,0.0,0.0,0.0]",
    "scenario.goal=[1.0,0.0]",
    "scenario.duration=12",
]


@pytest.mark.parametrize(
    "overrides,key",
    [
        (["scenario=obstacle_sim"], r"scenario: obstacle_sim is written for system 'dubins'"),
        ([*COURSE], r"scenario\.legacy\._target_: must be set"),
        (
            [*COURSE, "scenario.legacy._target_=kcbf.legacy.GoToGoalAndReturn"],
            r"scenario\.legacy: GoToGoalAndReturn drives a Dubins car",
        ),
        (
            [*COURSE, "scenario.legacy._target_=point_mass.GoToGoal", "scenario.start=[0,0]"],
            r"scenario\.start",
        ),
        (
            [*COURSE, "scenario.legacy._target_=point_mass.GoToGoal", "filter=swarm"],
            r"filter: .* of kind 'swarm'",
        ),
        (
            [*COURSE, "scenario.legacy._target_=point_mass.GoToGoal", "+filter.max_neighbours=3"],
            r"filter\.max_neighbours: not an option of kcbf\.safety\.filter\.RobustCBFFilter",
        ),
        (
            [*COURSE, "scenario.legacy._target_=point_mass.GoToGoal", "+scenario.legacy.speed=2"],
            r"scenario\.legacy\.speed: not an option of point_mass\.GoToGoal",
        ),
    ],
)
def test_evaluation_mismatches_fail_at_start(pm_ckpt, tmp_path, overrides, key):
    run = tmp_path / "eval"
    with pytest.raises(ValueError, match=key):
        pipeline.evaluate(small_cfg(*PM, f"checkpoint={pm_ckpt[0]}", *overrides), run)
    assert not run.exists() or not any(run.iterdir())


def test_a_checkpoint_of_another_system_is_refused(pm_ckpt, tmp_path):
    from kcbf import CheckpointError

    with pytest.raises(
        CheckpointError,
        match=r"trained for system point_mass\.PointMass .* the config names "
        r"kcbf\.systems\.dubins\.DubinsCar",
    ):
        pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={pm_ckpt[0]}"), tmp_path / "e")


def test_the_point_mass_is_filtered_through_the_obstacles(pm_ckpt, tmp_path):
    ckpt, train_metrics = pm_ckpt
    assert train_metrics["bound_coverage"] == 1.0 and train_metrics["bound_K_median_m"] < 0.005
    m = pipeline.evaluate(
        small_cfg(*PM, f"checkpoint={ckpt}", *COURSE, "scenario.legacy._target_=point_mass.GoToGoal"),
        tmp_path / "eval",
    )
    assert m["collisions"] == 0 and m["violation_samples"] == 0 and m["goal_reached"]
    raw = pipeline.episode(
        small_cfg(*PM, f"checkpoint={ckpt}", *COURSE, "scenario.legacy._target_=point_mass.GoToGoal"),
        pipeline.load_checked_controller(small_cfg(*PM), str(ckpt)),
        filtered=False,
    )
    assert raw.metrics["collisions"] >= 1  # the course is a real test: unfiltered, it drives through
    ctrl_cfg = json.loads(json.dumps(pipeline.load_checked_controller(small_cfg(*PM), str(ckpt)).cfg))
    assert ctrl_cfg["system"] == {"_target_": "point_mass.PointMass", "a_max": 1.0, "v_max": 0.5}


# ---- the method side does not know which robot it serves ------------------------------------------------
def test_no_system_specific_branch_on_the_method_side():
    pattern = re.compile(
        r"isinstance\([^)]*(Quadrotor|DubinsCar|HoverPD|BrakeAndTurn|PointMass)"
        r"|name *== *\"(dubins|quadrotor)\"|system *== *\"|from kcbf\.(systems|backup)\.(dubins|"
        r"quadrotor)|from kcbf\.legacy"
    )
    hits = []
    for folder in ("bounds", "koopman", "safety", "pipeline"):
        for p in (REPO / "kcbf" / folder).rglob("*.py"):
            if folder == "pipeline" and p.parent.name == "scenarios" and p.stem == "landing":
                continue  # the landing scenario is task side: written for the quadrotor, it says so
            for i, line in enumerate(p.read_text().splitlines(), 1):
                if pattern.search(line):
                    hits.append(f"{p.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


# ---- the worked example, by the stock CLI ---------------------------------------------------------------
def _cli(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ""}
    return subprocess.run(
        [sys.executable, str(REPO / script), *args, "progress=false", "logger=none"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_worked_example_end_to_end_by_the_stock_cli(tmp_path):
    """examples/point_mass: its README's commands (from its folder, module importable from there), then the
    controller in a fresh process with allow_imports=True."""
    runs = tmp_path / "runs"
    out = _cli(
        "train.py",
        "--config-dir",
        "conf",
        "experiment=point_mass",
        f"hydra.run.dir={runs / 'train'}",
        cwd=EXAMPLE,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    out = _cli(
        "eval.py",
        "--config-dir",
        "conf",
        "experiment=point_mass",
        f"checkpoint={runs / 'train' / 'controller.pt'}",
        f"hydra.run.dir={runs / 'eval'}",
        cwd=EXAMPLE,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    m = json.loads((runs / "eval" / "metrics.json").read_text())
    assert m["collisions"] == 0 and m["goal_reached"] and m["fallback_steps"] < 5
    t = json.loads((runs / "train" / "train_metrics.json").read_text())
    assert t["bound_coverage"] == 1.0 and t["certificate"] == "certified"  # declared, not derived (pwa)
    code = (
        "import json, torch, kcbf; c = kcbf.load_controller({!r}, allow_imports=True); "
        "x = torch.tensor([[0.1, -0.2, 0.3, -0.1], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64); "
        "xs, Q = c.predict(x); e = c.error_bound(x); "
        "drift = (xs[1, :, :2] - x[1, :2]).norm(dim=-1); "
        "print(json.dumps({{'module': type(c.system).__module__, 'shape': list(xs.shape), "
        "'bound': float(e[0, -1]), 'rest': float(drift.max()), 'covered': bool((drift <= e[1]).all())}}))"
    )
    fresh = subprocess.run(
        [sys.executable, "-c", code.format(str(runs / "train" / "controller.pt"))],
        cwd=EXAMPLE,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    r = json.loads(fresh.stdout.strip().splitlines()[-1])
    assert r["module"] == "point_mass" and r["shape"] == [2, 17, 4]
    assert 0 < r["bound"] < 0.05 and r["rest"] < 1e-3  # a robot at rest (nearly) stays there in the model,
    assert r["covered"]  # and the bound covers what it does not


def test_the_python_route_records_what_was_trained():
    """fit_controller with objects built in Python: ctrl.cfg names their classes and options, not the default
    config's Dubins car."""
    from point_mass import Brake, PointMass

    from kcbf.data import collect_backup_data

    system = PointMass(a_max=0.8)
    backup = Brake(system)
    data = collect_backup_data(
        system, backup, [-1, -1, -0.4, -0.4], [1, 1, 0.4, 0.4], 40, 17, 0.1, 0.02, seed=0, progress=False
    )
    ctrl = pipeline.fit_controller(small_cfg("dictionary=monomial"), system, backup, data)
    assert ctrl.cfg["system"] == {"_target_": "point_mass.PointMass", "a_max": 0.8, "v_max": 0.5}
    assert ctrl.cfg["backup"] == {"_target_": "point_mass.Brake", "v_scale": 0.1}
    assert ctrl.components["system"]["class"] == "point_mass.PointMass"


def test_the_command_line_imports_only_the_classes_its_config_names(pm_ckpt, tmp_path):
    """A checkpoint that names a class the config does not (a tampered or foreign file) is refused before
    anything is imported: its module would run at import."""
    from kcbf.export import read_checkpoint, save_checkpoint

    payload = read_checkpoint(pm_ckpt[0])
    payload["components"]["backup"]["class"] = "evilmod.Backdoor"
    bad = tmp_path / "bad.pt"
    save_checkpoint(payload, bad)
    marker = tmp_path / "ran"
    (tmp_path / "evilmod.py").write_text(f"open({str(marker)!r}, 'w').write('x')\nclass Backdoor: pass\n")
    sys.path.insert(0, str(tmp_path))
    try:
        with pytest.raises(ValueError, match=r"trained for backup evilmod\.Backdoor"):
            pipeline.load_checked_controller(small_cfg(*PM), str(bad))
    finally:
        sys.path.remove(str(tmp_path))
    assert not marker.exists()
