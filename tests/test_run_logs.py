"""Outputs tools can read: the results table in Hydra's run log (<run>/<task>.log, logger "kcbf"), and the
run's hyperparameters with its final metrics in TensorBoard's HParams data, for train, eval and Monte
Carlo runs."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import REPO, small_cfg, train_small

from kcbf.pipeline.run import final_metrics, hparams, run


def hparams_record(tb: Path) -> tuple[dict, dict[str, float]]:
    """The hyperparameters (session start) and the HParams metrics' last values of a run's tb/ folder, read
    back as TensorBoard reads them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    ea = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    ea.Reload()
    content = ea.PluginTagToContent("hparams")
    data = {tag: plugin_data_pb2.HParamsPluginData.FromString(raw) for tag, raw in content.items()}
    start = data["_hparams_/session_start_info"].session_start_info
    values = {}
    for k, v in start.hparams.items():
        kind = v.WhichOneof("kind")
        values[k] = getattr(v, kind)
    tags = [m.name.tag for m in data["_hparams_/experiment"].experiment.metric_infos]
    metrics = {t: ea.Scalars(t)[-1].value for t in tags}
    return values, metrics


def test_train_cli_logs_the_table_and_writes_hparams(tmp_path):
    """A tiny `python train.py experiment=dubins_obstacle ...`: D/train.log (Hydra's job log) holds the
    metrics table, and D/tb itself (not a sub-run folder) the hparams with the final metrics."""
    run_dir = tmp_path / "D"
    cmd = [sys.executable, str(REPO / "train.py"), "experiment=dubins_obstacle", "data.n_trajectories=60",
           "seed=3", "progress=false", "logger=tensorboard", f"hydra.run.dir={run_dir}"]
    out = subprocess.run(cmd, cwd=tmp_path, env={**os.environ, "PYTHONPATH": ""}, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    log = (run_dir / "train.log").read_text()
    train_metrics = json.loads((run_dir / "train_metrics.json").read_text())
    assert f"[kcbf][INFO] - train results ({run_dir}):" in log
    assert "| metric | value |" in log
    assert f"| bound_coverage | {train_metrics['bound_coverage']:.4g} |" in log
    assert f"| train_trajectories | {train_metrics['train_trajectories']} |" in log
    assert not [p for p in (run_dir / "tb").iterdir() if p.is_dir()]  # no sub-run folder
    values, metrics = hparams_record(run_dir / "tb")
    assert values["task"] == "train" and values["seed"] == 3 and values["horizon"] == 16
    assert values["data.n_trajectories"] == 60
    assert values["dictionary._target_"] == "kcbf.dictionaries.factories.handcrafted"
    assert "filter.alpha" not in values  # a training run's hyperparameters are its training groups
    assert metrics["hparam/bound_coverage"] == pytest.approx(train_metrics["bound_coverage"])
    assert metrics["hparam/val_err_mean_m"] == pytest.approx(train_metrics["val_err_mean_m"], rel=1e-6)
    assert metrics["hparam/gains_certified"] == 1.0


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path, _ = train_small(tmp_path_factory.mktemp("run_logs"))
    return path


def test_eval_and_monte_carlo_write_hparams_and_log_results(ckpt, tmp_path, monkeypatch, caplog):
    """`run` outside Hydra (run folder = cwd): an evaluation's and a Monte Carlo run's tb/ hold their
    hyperparameters (filter, scenario, mc; the checkpoint, not the config's training groups) and metrics."""
    caplog.set_level("INFO", logger="kcbf")
    ev = tmp_path / "eval"
    ev.mkdir()
    monkeypatch.chdir(ev)
    cfg = small_cfg(
        "experiment=dubins_obstacle", f"checkpoint={ckpt}", "logger=tensorboard", "filter.alpha=1.5"
    )
    run("eval", cfg)
    m = json.loads((ev / "metrics.json").read_text())
    values, metrics = hparams_record(ev / "tb")
    assert values["task"] == "eval" and values["filter.alpha"] == 1.5 and values["checkpoint"] == str(ckpt)
    assert values["scenario._target_"] == "kcbf.pipeline.scenarios.ObstacleCourse"
    assert not any(k.startswith(("data.", "dictionary.")) for k in values)
    assert metrics["hparam/min_true_barrier"] == pytest.approx(m["min_true_barrier"])
    assert "hparam/time_to_goal_s" in metrics or m.get("time_to_goal_s") is None
    assert "eval results" in caplog.text and "| min_true_barrier |" in caplog.text

    mc = tmp_path / "mc"
    mc.mkdir()
    monkeypatch.chdir(mc)
    cfg = small_cfg("experiment=dubins_swarm", f"checkpoint={ckpt}", "logger=tensorboard", "mc.episodes=1",
                    "scenario.n_agents=2", "scenario.duration=3", "scenario.animation=false")
    run("montecarlo", cfg)
    summary = json.loads((mc / "summary.json").read_text())
    values, metrics = hparams_record(mc / "tb")
    assert values["task"] == "montecarlo" and values["mc.episodes"] == 1 and values["scenario.n_agents"] == 2
    assert metrics["hparam/collision_rate"] == pytest.approx(summary["collision_rate"])
    dist = summary["min_pairwise_distance_m"]["min"]
    assert metrics["hparam/min_pairwise_distance_m/min"] == pytest.approx(dist)
    assert "montecarlo summary" in caplog.text


def test_hparams_select_by_task():
    train = hparams("train", small_cfg("experiment=dubins_obstacle"))
    assert {"seed", "horizon", "data.n_trajectories", "edmd.ridge", "system.v_max"} <= set(train)
    assert not any(k.startswith(("filter.", "scenario.", "mc.", "trainer.")) for k in train)
    learned = hparams("train", small_cfg("experiment=dubins_obstacle", "dictionary=neural"))
    assert "trainer.lr" in learned and "dictionary.width" in learned
    # an evaluation without a checkpoint trains with the config first: both groups
    ev = hparams("eval", small_cfg("experiment=dubins_swarm"))
    assert "data.n_trajectories" in ev and "filter.pair_alpha" in ev and "mc.episodes" not in ev
    assert all(isinstance(v, bool | int | float | str) for v in ev.values())


def test_final_metrics_keep_finite_numbers_flattened():
    m = {"a": 1, "b": math.nan, "c": math.inf, "d": "text", "e": True, "f": [1, 2]}
    m["g"] = {"h": 2.5, "i": None}
    assert final_metrics(m) == {"hparam/a": 1.0, "hparam/e": 1.0, "hparam/g/h": 2.5}
