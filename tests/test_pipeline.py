"""End to end through `kcbf.pipeline` (no Hydra CLI): train, evaluate the paper's V.A scenarios, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import REFERENCE, small_cfg, train_small

from kcbf import load_controller, pipeline


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("train")
    path, metrics = train_small(run)
    return path, metrics


def test_training_writes_outputs_and_certifies_held_out(trained):
    path, m = trained
    run = path.parent
    assert (run / "controller.pt").exists() and (run / "dataset.npz").exists()
    assert json.loads((run / "train_metrics.json").read_text())["bound_coverage"] == m["bound_coverage"]
    assert m["bound_coverage"] == 1.0  # held-out trajectories, jointly over k
    assert m["bound_K_median_m"] < 5e-3  # usable: millimetres, not metres
    assert m["prop2_K_median_m"] > 100 * m["bound_K_median_m"]  # the paper's bound as printed is useless
    assert m["val_err_K_max_m"] < 5e-3
    assert m["gains_certified"] is True


@pytest.mark.parametrize("experiment", ["dubins_obstacle", "dubins_robotarium"])
def test_scenarios_safe_and_reach_goal(trained, tmp_path, experiment):
    path, _ = trained
    cfg = small_cfg(f"experiment={experiment}", f"checkpoint={path}")
    m = pipeline.evaluate(cfg, tmp_path)
    assert m["min_true_barrier"] >= 0.0 and m["violation_samples"] == 0 and m["collisions"] == 0
    assert m["goal_reached"]
    if experiment == "dubins_robotarium":
        assert m["returned"]
    r = np.load(tmp_path / "rollout.npz")
    T = r["t"].shape[0]
    assert (
        r["x"].shape == (T, 1, 4) and r["u"].shape == (T - 1, 1, 2) and r["u_nominal"].shape == (T - 1, 1, 2)
    )
    assert r["obstacles"].shape == (1, 3)
    assert (tmp_path / "path.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["collisions"] == 0


def test_unfiltered_legacy_collides(trained):
    """The scenario is a real test: without the filter the legacy controller drives through the obstacle."""
    path, _ = trained
    cfg = small_cfg("experiment=dubins_obstacle", f"checkpoint={path}")
    m = pipeline.episode(cfg, load_controller(path), filtered=False).metrics
    assert m["min_true_barrier"] < 0 and m["collisions"] >= 1


def test_overrides_move_the_obstacle(trained, tmp_path):
    path, _ = trained
    cfg = small_cfg(
        "experiment=dubins_obstacle",
        f"checkpoint={path}",
        "scenario.obstacles=[[0.4,0.02,0.08]]",
        "scenario.start=[0.0,0.0,0.0,0.0]",
        "scenario.goal=[0.8,0.0]",
        "scenario.duration=12",
        "filter.alpha=1.5",
        "seed=3",
    )
    m = pipeline.evaluate(cfg, tmp_path)
    r = np.load(tmp_path / "rollout.npz")
    np.testing.assert_allclose(r["obstacles"], [[0.4, 0.02, 0.08]])
    assert m["min_true_barrier"] >= 0 and m["goal_reached"]
    assert r["t"][-1] == pytest.approx(12.0)


def test_train_from_recorded_npz_and_reference_mat(trained, tmp_path):
    path, _ = trained
    npz = path.parent / "dataset.npz"
    m = pipeline.train(small_cfg(f"data.path={npz}"), tmp_path / "npz")
    assert m["bound_coverage"] == 1.0
    cfg = small_cfg("experiment=dubins_reference")  # data.path: ${kcbf_data:...}, the packaged copy
    assert cfg.data.path == str(REFERENCE / "dubin_train_data.mat")
    m = pipeline.train(cfg, tmp_path / "mat")
    assert m["train_trajectories"] == 160 and m["bound_coverage"] == 1.0


@pytest.mark.parametrize(
    "override,key",
    [
        ("edmd.ridge=-1", "edmd.ridge"),
        ("horizon=0", "horizon"),
        ("data.n_samples=5", "data.n_samples"),
        ("dictionary=monomial dictionary.degree=0", "dictionary.degree"),
        ("bound.symmetry=affine", "bound.symmetry"),
        ("data.val_fraction=1.5", "data.val_fraction"),
    ],
)
def test_impossible_config_fails_naming_the_key(tmp_path, override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        pipeline.train(small_cfg(*override.split()), tmp_path)


def test_eval_without_checkpoint_says_so(tmp_path):
    with pytest.raises(ValueError, match="checkpoint"):
        pipeline.evaluate(small_cfg(), tmp_path)
