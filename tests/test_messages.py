"""Bad config values and bad recorded files fail at start with a ValueError naming the key or the file (and
nothing is written into the run folder)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.io
from _helpers import small_cfg

from kcbf import load_controller, pipeline
from kcbf.config import load_config
from kcbf.data import TrajectoryDataset


@pytest.fixture(scope="module")
def trained(small_dubins_checkpoint):
    """A small Dubins controller and the dataset it was fitted on (Ts = 0.1 s)."""
    return small_dubins_checkpoint, small_dubins_checkpoint.parent / "dataset.npz"


def _key(key: str) -> str:
    return "^" + re.escape(key) + ":"


# ---- numbers that are not numbers -----------------------------------------------------------------------
@pytest.mark.parametrize("override,key", [
    ("horizon=abc", "horizon"),
    ("horizon=2.5", "horizon"),
    ("seed=1.5", "seed"),
    ("data.n_trajectories=many", "data.n_trajectories"),
    ("data.n_samples=nan", "data.n_samples"),
    ("data.val_fraction=half", "data.val_fraction"),
    ("data.Ts=fast", "data.Ts"),
    ("data.ts=inf", "data.ts"),
    ("edmd.ridge=small", "edmd.ridge"),
    ("edmd.max_spectral_radius=one", "edmd.max_spectral_radius"),
    ("bound.n_candidates=eight", "bound.n_candidates"),
    ("bound.ood_margin=wide", "bound.ood_margin"),
    ("bound.max_anchors=lots", "bound.max_anchors"),
    ("dictionary=neural trainer.lr=fast", "trainer.lr"),
    ("dictionary=neural trainer.stability.target=high", "trainer.stability.target"),
    ("overwrite=yes", "overwrite"),
])
def test_non_numeric_config_values_name_the_key(tmp_path, override, key):
    with pytest.raises(ValueError, match=_key(key)):
        pipeline.train(small_cfg(*override.split()), tmp_path)
    assert list(tmp_path.iterdir()) == []


# ---- scenarios ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("override,key", [
    ("scenario.duration=nan", "scenario.duration"),
    ("scenario.duration=inf", "scenario.duration"),
    ("scenario.duration=0", "scenario.duration"),
    ("scenario.duration=-3", "scenario.duration"),
    ("scenario.duration=long", "scenario.duration"),
    ("scenario.start=[0.0,0.0,fast,0.0]", "scenario.start[2]"),
    ("scenario.start=[0.0,0.0,0.1,inf]", "scenario.start[3]"),
    ("scenario.goal=[1.0]", "scenario.goal"),
    ("scenario.goal=[1.0,nan]", "scenario.goal[1]"),
])
def test_single_agent_scenario_values_name_the_key(trained, tmp_path, override, key):
    cfg = small_cfg("experiment=dubins_obstacle", f"checkpoint={trained[0]}", override)
    with pytest.raises(ValueError, match=_key(key)):
        pipeline.evaluate(cfg, tmp_path)
    assert list(tmp_path.iterdir()) == []


SWARM_BAD = [("scenario.n_agents=2.5", "scenario.n_agents"), ("scenario.duration=inf", "scenario.duration"),
             ("scenario.deadlock_time=0", "scenario.deadlock_time")]
# also named by the swarm layout and the filter, but there only once a Monte Carlo run has begun writing
NAMED_LATE = [("scenario.n_agents=0", "scenario.n_agents"), ("scenario.radius=-0.8", "scenario.radius"),
              ("scenario.d_min=nan", "scenario.d_min")]


@pytest.mark.parametrize("run,override,key", [("evaluate", *b) for b in SWARM_BAD]
                         + [("monte_carlo", *b) for b in SWARM_BAD + NAMED_LATE])
def test_swarm_scenario_values_name_the_key(trained, tmp_path, override, key, run):
    cfg = small_cfg("experiment=dubins_swarm", f"checkpoint={trained[0]}", "mc.episodes=1", override)
    with pytest.raises(ValueError, match=_key(key)):
        getattr(pipeline, run)(cfg, tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("override,key", [
    ("scenario.dt=0", "scenario.dt"),
    ("scenario.duration=nan", "scenario.duration"),
    ("scenario.land_altitude=low", "scenario.land_altitude"),
    ("scenario.starts=[[0.0,0.0]]", "scenario.starts[0]"),
    ("scenario.starts=[[0.0,0.0,inf]]", "scenario.starts[0][2]"),
    ("scenario.starts=[[0.0,0.0,1.0],[0.0,0.0,0.01]]", "scenario.starts[1]"),
])
def test_landing_scenario_values_name_the_key_before_the_checkpoint_is_read(tmp_path, override, key):
    missing = tmp_path / "nowhere" / "controller.pt"  # never opened: the scenario is checked first
    cfg = load_config(["progress=false", "logger=none", "experiment=quadrotor_landing",
                       f"checkpoint={missing}", override])
    run = tmp_path / "eval"
    with pytest.raises(ValueError, match=_key(key)):
        pipeline.evaluate(cfg, run)
    assert not run.exists()


# ---- the training / validation split ----------------------------------------------------------------------
@pytest.mark.parametrize("overrides", [
    ["data.n_trajectories=2"],                                          # 0.2 of 2: no validation trajectory
    ["data.n_trajectories=2", "data.val_fraction=0.5", "dictionary=neural"],  # 1 left to train and stop on
])
def test_a_split_that_leaves_a_side_empty_is_refused_before_anything_is_written(tmp_path, overrides):
    with pytest.raises(ValueError, match=r"^data\.n_trajectories / data\.val_fraction:"):
        pipeline.train(small_cfg(*overrides), tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_recorded_file_too_small_to_split_names_the_file(tmp_path):
    x = np.zeros((2, 20, 4))
    x[:, :, 2] = 0.1
    TrajectoryDataset(x, [20, 20], 0.1).save(tmp_path / "two.npz")
    with pytest.raises(ValueError, match=r"^data\.n_trajectories / data\.val_fraction: 2 trajectories "
                                         r"\(in data\.path .*two\.npz\)"):
        pipeline.train(small_cfg(f"data.path={tmp_path / 'two.npz'}"), tmp_path / "run")
    assert not (tmp_path / "run" / "dataset.npz").exists()


# ---- damaged recorded files -----------------------------------------------------------------------------
def _damaged(src, dst, how: str):
    raw = bytearray(src.read_bytes())
    if how == "truncated":
        raw = raw[: len(raw) // 2]
    else:  # one flipped byte in the middle of the trajectories
        raw[len(raw) // 2] ^= 0xFF
    dst.write_bytes(bytes(raw))
    return dst


@pytest.mark.parametrize("how", ["truncated", "flipped"])
def test_a_damaged_npz_names_data_path_and_the_file(trained, tmp_path, how):
    bad = _damaged(trained[1], tmp_path / f"{how}.npz", how)
    with pytest.raises(ValueError, match=rf"^data\.path: .*{how}\.npz.* truncated or corrupted"):
        pipeline.train(small_cfg(f"data.path={bad}"), tmp_path / "run")
    assert not (tmp_path / "run" / "dataset.npz").exists()


@pytest.mark.parametrize("how", ["truncated", "flipped"])
def test_a_damaged_mat_names_data_path_and_the_file(tmp_path, how):
    cells = np.empty((1, 3), dtype=object)
    for i in range(3):
        cells[0, i] = np.random.default_rng(i).normal(size=(400, 4))
    scipy.io.savemat(tmp_path / "good.mat", {"X_train": cells}, do_compression=True)
    bad = _damaged(tmp_path / "good.mat", tmp_path / f"{how}.mat", how)
    with pytest.raises(ValueError, match=rf"^data\.path: .*{how}\.mat.* truncated or corrupted"):
        pipeline.train(small_cfg(f"data.path={bad}", "data.Ts=0.1"), tmp_path / "run")


# ---- the sampling period of recorded files ---------------------------------------------------------------
def test_a_recorded_period_that_contradicts_data_ts_is_refused(trained, tmp_path):
    refused = (r"^data\.Ts: .*dataset\.npz was recorded every 0\.1 s but the config says data\.Ts=0\.2; "
               r"set data\.Ts=0\.1, or data\.Ts=null")
    with pytest.raises(ValueError, match=refused):
        pipeline.train(small_cfg(f"data.path={trained[1]}", "data.Ts=0.2"), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


def test_data_ts_null_takes_the_recorded_period(trained, tmp_path):
    m = pipeline.train(small_cfg(f"data.path={trained[1]}", "data.Ts=null"), tmp_path)
    assert load_controller(tmp_path / "controller.pt").Ts == 0.1
    assert m["bound_coverage"] == 1.0


def test_a_mat_whose_t_train_contradicts_data_ts_is_refused(tmp_path):
    cells, times = np.empty((1, 2), dtype=object), np.empty((1, 2), dtype=object)
    for i in range(2):
        cells[0, i] = np.zeros((20, 4))
        times[0, i] = np.arange(20) * 0.05
    scipy.io.savemat(tmp_path / "rec.mat", {"X_train": cells, "T_train": times})
    with pytest.raises(ValueError, match=r"^data\.Ts: .*rec\.mat was recorded every 0\.05 s"):
        pipeline.get_data(small_cfg(f"data.path={tmp_path / 'rec.mat'}"), *pipeline.make_world(small_cfg()))
