"""What a run leaves in its folder: strict JSON only, every file written atomically (no orphan temporary
files, even after a SIGKILL), and run folders that never mix two runs."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _helpers import REPO, small_cfg, train_small

from kcbf import load_controller, pipeline
from kcbf._io import strict_json, write_json, write_jsonl
from kcbf.config import load_config
from kcbf.rundir import prepare_run_dir

LANDING_TINY = ["progress=false", "logger=none", "experiment=quadrotor_landing", "horizon=10",
                "data.n_samples=21", "data.n_trajectories=60", "data.collector.n_runs=10",
                "data.collector.descent.run_time=1.0",
                "bound.max_anchors=200", "bound.first_order.anchors=20", "scenario.descent_states=20",
                "scenario.duration=0.1", "edmd.max_spectral_radius=null", "scenario.variant=3"]


def strict_loads(text: str):
    """json.loads that refuses NaN, Infinity and -Infinity, as JSON.parse and jq do."""
    def refuse(const: str):
        raise ValueError(f"non-standard JSON constant {const}")

    return json.loads(text, parse_constant=refuse)


def parse_all_json(root: Path) -> dict[str, object]:
    """Every *.json and every line of every *.jsonl under `root`, parsed strictly ({relative path: value})."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*.json")):
        out[str(p.relative_to(root))] = strict_loads(p.read_text())
    for p in sorted(root.rglob("*.jsonl")):
        out[str(p.relative_to(root))] = [strict_loads(line) for line in p.read_text().splitlines()]
    return out


# ---- strict JSON ------------------------------------------------------------------------------------------
def test_write_json_writes_non_finite_numbers_as_null(tmp_path):
    obj = {"nan": math.nan, "inf": math.inf, "ninf": -math.inf, "np_nan": np.float64("nan"),
           "np32": np.float32(0.5), "np_int": np.int64(3), "flag": np.bool_(True),
           "arr": np.array([1.0, np.nan, np.inf]), "nested": [{"t": (math.nan, 2.0)}], "ok": 1.25}
    back = strict_loads(write_json(tmp_path / "m.json", obj).read_text())
    assert back == {"nan": None, "inf": None, "ninf": None, "np_nan": None, "np32": 0.5, "np_int": 3,
                    "flag": True, "arr": [1.0, None, None], "nested": [{"t": [None, 2.0]}], "ok": 1.25}
    assert strict_json({"x": [math.nan]}) == {"x": [None]}


def test_write_jsonl_one_strict_object_per_line(tmp_path):
    write_jsonl(tmp_path / "e.jsonl", [{"a": math.nan}, {"a": 1.0}])
    lines = (tmp_path / "e.jsonl").read_text().splitlines()
    assert [strict_loads(s) for s in lines] == [{"a": None}, {"a": 1.0}]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny train, an eval that does not reach its goal, a swarm eval, a 2-episode Monte Carlo that does not
    complete, and a tiny landing train + eval (~40 s in all on a 2-core machine)."""
    root = tmp_path_factory.mktemp("runs")
    ckpt, _ = train_small(root / "train")
    pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={ckpt}", "scenario.duration=2"),
                      root / "eval_short")
    swarm = ("experiment=dubins_swarm", f"checkpoint={ckpt}", "scenario.n_agents=3", "scenario.duration=3")
    pipeline.evaluate(small_cfg(*swarm), root / "swarm")
    pipeline.monte_carlo(small_cfg(*swarm, "scenario.animation=false"), root / "mc", episodes=2)
    pipeline.train(load_config(LANDING_TINY), root / "landing_train")
    pipeline.evaluate(
        load_config([*LANDING_TINY, f"checkpoint={root / 'landing_train' / 'controller.pt'}"]),
        root / "landing_eval")
    return root


def test_run_outputs_are_strict_json_and_complete(runs):
    parsed = parse_all_json(runs)
    assert set(parsed) == {"train/train_metrics.json", "eval_short/metrics.json", "swarm/metrics.json",
                           "mc/summary.json", "mc/episodes.jsonl", "landing_train/train_metrics.json",
                           "landing_eval/metrics.json"}
    short = parsed["eval_short/metrics.json"]
    assert short["goal_reached"] is False and short["returned"] is False
    assert short["time_to_goal_s"] is None and short["time_to_return_s"] is None
    episodes = parsed["mc/episodes.jsonl"]
    assert len(episodes) == 2 and all(e["time_to_complete_s"] is None for e in episodes)
    assert parsed["mc/summary.json"]["time_to_complete_s"] == {}  # no episode completed
    landing = parsed["landing_eval/metrics.json"]
    assert not landing["all_landed"] and landing["max_impact_speed_m_s"] is None
    # the other outputs: complete files, no temporary file left beside them
    assert not list(runs.rglob("*.tmp"))
    assert np.load(runs / "eval_short" / "rollout.npz")["x"].shape[1:] == (1, 4)
    assert np.load(runs / "landing_eval" / "rollout_3.npz")["x"].shape[1:] == (3, 16)
    for fig in ("eval_short/path.png", "swarm/paths.png", "mc/worst_paths.png", "landing_eval/landing.png"):
        assert (runs / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
    assert (runs / "swarm" / "swap.gif").read_bytes()[:6] == b"GIF89a"


class _Recorder:
    """A stand-in for TensorBoard's SummaryWriter that keeps the scalars."""

    def __init__(self):
        self.scalars: dict[str, float] = {}

    def add_scalar(self, tag, value, step=None):
        self.scalars[tag] = value

    def add_figure(self, *args, **kwargs):
        pass

    def add_text(self, *args, **kwargs):
        pass


def test_landing_tensorboard_skips_missing_values(runs, tmp_path):
    rec = _Recorder()
    cfg = load_config([*LANDING_TINY, f"checkpoint={runs / 'landing_train' / 'controller.pt'}"])
    out = pipeline.evaluate(cfg, tmp_path, writer=rec)
    assert math.isnan(out["max_impact_speed_m_s"])  # nobody landed in 0.1 s
    assert "landing/variant3/max_impact_speed_m_s" not in rec.scalars
    assert rec.scalars["landing/variant3/min_pairwise_distance_m"] == pytest.approx(
        out["min_pairwise_distance_m"], rel=1e-12)


# ---- atomic writes ----------------------------------------------------------------------------------------
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_atomic_write_removes_stale_temps_of_dead_processes_only(tmp_path):
    target = tmp_path / "metrics.json"
    stale = tmp_path / f".metrics.json.{_dead_pid()}.0.tmp"
    stale.write_bytes(b"")
    live = tmp_path / f".metrics.json.{os.getppid()}.0.tmp"  # a running process may still be writing it
    live.write_bytes(b"")
    other = tmp_path / f".summary.json.{_dead_pid()}.0.tmp"  # another target's: its own next write cleans it
    other.write_bytes(b"")
    write_json(target, {"a": 1})
    assert not stale.exists() and live.exists() and other.exists()
    assert strict_loads(target.read_text()) == {"a": 1}


_SLOW_WRITER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("kcbf_io", sys.argv[1])
io = importlib.util.module_from_spec(spec)
spec.loader.exec_module(io)

def slow(fh):
    fh.write(b"half of the new")
    fh.flush()
    print("writing", flush=True)
    time.sleep(30)

io.atomic_write(sys.argv[2], slow)
"""


def test_sigkill_during_a_write_keeps_the_target_and_the_next_write_cleans_up(tmp_path):
    target = tmp_path / "summary.json"
    write_json(target, {"old": True})
    child = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(REPO / "kcbf" / "_io.py"), str(target)],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "writing"
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=5)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    orphans = list(tmp_path.glob(f".summary.json.{child.pid}.*.tmp"))
    assert len(orphans) == 1 and orphans[0].read_bytes() == b"half of the new"
    assert strict_loads(target.read_text()) == {"old": True}  # the kill left the previous file intact
    write_json(target, {"new": True})
    assert strict_loads(target.read_text()) == {"new": True}
    assert list(tmp_path.iterdir()) == [target]


def test_a_figure_cut_short_leaves_no_partial_file(runs, tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    def dying_savefig(self, fname, **kwargs):
        if hasattr(fname, "write"):
            fname.write(b"\x89PNG half")
        else:
            Path(fname).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", dying_savefig)
    cfg = small_cfg("experiment=dubins_obstacle", f"checkpoint={runs / 'train' / 'controller.pt'}",
                    "scenario.duration=1")
    with pytest.raises(KeyboardInterrupt):
        pipeline.evaluate(cfg, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "rollout.npz"]


# ---- run folders --------------------------------------------------------------------------------------
def _earlier_run(folder: Path) -> None:
    """A folder as a previous run and Hydra leave it."""
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text("seed: 1\n")
    (folder / "train.log").write_text("log\n")
    (folder / "controller.pt").write_bytes(b"old controller")
    (folder / "train_metrics.json").write_text("{}")
    (folder / "trainer").mkdir()
    (folder / "trainer" / "last.pt").write_bytes(b"old")
    (folder / "tb").mkdir()
    (folder / "path.png").write_bytes(b"old")
    (folder / "rollout_2.npz").write_bytes(b"old")
    (folder / "notes.txt").write_text("mine\n")


def test_training_into_a_used_folder_is_refused_and_touches_nothing(tmp_path):
    _earlier_run(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    refused = r"already holds outputs .*controller\.pt.*overwrite=true.*hydra\.run\.dir"
    with pytest.raises(ValueError, match=refused):
        pipeline.train(small_cfg(), tmp_path)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "controller.pt").read_bytes() == b"old controller"


def test_overwrite_deletes_only_our_outputs_and_a_failed_run_leaves_none(tmp_path):
    run = tmp_path / "run"
    _earlier_run(run)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="truncated or corrupted"):  # fails after the folder was cleaned
        pipeline.train(small_cfg(f"data.path={bad}", "overwrite=true"), run)
    assert sorted(p.name for p in run.iterdir()) == [".hydra", "notes.txt", "train.log"]


def test_eval_refuses_a_stale_nested_training_folder(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "controller.pt").write_bytes(b"old")
    with pytest.raises(ValueError, match=r"already holds outputs .*train/"):
        pipeline.evaluate(small_cfg("experiment=dubins_swarm", "scenario.n_agents=2"), tmp_path)


def test_overwrite_never_deletes_the_checkpoint_it_reads(tmp_path):
    _earlier_run(tmp_path)
    ckpt = tmp_path / "controller.pt"
    with pytest.raises(ValueError, match=r"checkpoint: .*lies among the outputs overwrite=true would delete"):
        pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={ckpt}", "overwrite=true"),
                          tmp_path)
    assert ckpt.read_bytes() == b"old controller"


def test_resume_keeps_the_trainer_folder(tmp_path):
    _earlier_run(tmp_path)
    prepare_run_dir(tmp_path, overwrite=True, keep=("trainer", "tb"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hydra", "notes.txt", "tb", "train.log", "trainer"]


def test_failed_training_leaves_no_dataset(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("fit failed")

    monkeypatch.setattr("kcbf.pipeline.training.fit_controller", fail)
    with pytest.raises(RuntimeError, match="fit failed"):
        pipeline.train(small_cfg(), tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_same_folder_twice_with_overwrite_gives_the_second_run(tmp_path):
    train_small(tmp_path, "seed=1")
    first = np.load(tmp_path / "dataset.npz")["x"]
    with pytest.raises(ValueError, match="already holds outputs"):
        train_small(tmp_path, "seed=2")
    train_small(tmp_path, "seed=2", "overwrite=true")
    second = np.load(tmp_path / "dataset.npz")["x"]
    assert not np.array_equal(first, second)
    assert load_controller(tmp_path / "controller.pt").cfg["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["controller.pt", "dataset.npz",
                                                          "train_metrics.json"]
