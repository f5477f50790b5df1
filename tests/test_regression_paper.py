"""The paper experiments' seeded results, pinned before the plug-in redesign (issue 14) moved the code.

Values recorded on 2026-12-20 from main at 2235d3b (this repo's 2-core CPU machine) with the configs as they
stand: `make demo`'s training (experiment=dubins_obstacle, seed 0, 400 trajectories) and its two obstacle
scenarios, the five-robot swaps (paper V.B), the first Monte Carlo episodes of the three swarm scenarios of
docs, and (slow) the landing experiment (paper V.C). A refactor must reproduce them; the tolerances only
absorb floating-point differences between machines (0.01 mm on distances, one control step on times).
"""

from __future__ import annotations

import json
import math

import pytest

from kcbf import pipeline

DIST = 1e-5  # m
STEP = 0.1 + 1e-9  # s, one control step of the Dubins experiments

TRAIN = {
    "val_err_K_mean_m": 5.991134652985808e-05,
    "val_err_K_max_m": 0.00046360469136227017,
    "bound_coverage": 1.0,
    "bound_K_median_m": 0.00019793506824019702,
    "bound_K_max_m": 0.0017455340779753267,
}
SCENARIOS = {
    "dubins_obstacle": {
        "min_obstacle_distance_m": 0.034074995805910197,
        "min_true_barrier": 0.004568604919763816,
        "time_to_goal_s": 6.7,
        "returned": False,
        "fallback_steps": 0,
        "violation_samples": 0,
        "bound_K_max_m": 0.002205902261825713,
    },
    "dubins_robotarium": {
        "min_obstacle_distance_m": 0.060767192654719526,
        "min_true_barrier": 0.027999528765023624,
        "time_to_goal_s": 12.3,
        "returned": True,
        "time_to_return_s": 24.5,
        "fallback_steps": 0,
        "violation_samples": 0,
        "bound_K_max_m": 0.0032095812946917966,
    },
}
SWARMS = {
    "dubins_swarm": {
        "min_pairwise_distance_m": 0.2122152755429863,
        "time_to_complete_s": 25.8,
        "fallback_steps": 0,
        "collisions": 0,
        "all_completed": True,
        "detours": 0,
    },
    "dubins_swarm_obstacle": {
        "min_pairwise_distance_m": 0.18658479783985565,
        "min_obstacle_distance_m": 0.009886613066087263,
        "time_to_complete_s": 36.6,
        "fallback_steps": 6,
        "collisions": 0,
        "all_completed": True,
        "detours": 2,
    },
}
# Monte Carlo episodes e = 0, 1, ... (start noise drawn with seed (0, e)): (min pairwise distance, min
# obstacle distance or None, all completed, time to complete or None, fallback steps). Two episodes were
# re-recorded after issue 13 made a negative robust barrier anywhere on the horizon a fallback in every filter
# (kcbf/safety/certify.py, condition 2): there a perturbed start met a certified-looking QP with h < 0.
MC = {
    "swarm5": (
        ["experiment=dubins_swarm"],
        [
            (0.20255731771573096, None, True, 26.2, 0),
            (0.20684593580242455, None, True, 25.8, 0),
            (0.20637834295166152, None, True, 26.1, 0),
        ],
    ),
    "swarm5_obstacle": (
        ["experiment=dubins_swarm_obstacle"],
        [
            (0.18713273499241104, 0.009891783266216175, True, 36.4, 5),
            (0.18932837639866917, 0.009960748320195001, True, 36.0, 6),  # before issue 13: 9.23 mm, 35.7 s, 4
            (0.1884222782548777, 0.009569100308450568, True, 37.8, 7),
        ],
    ),
    "swarm10": (
        ["experiment=dubins_swarm", "scenario.n_agents=10"],
        [
            (0.17707709783803963, None, True, 36.4, 22),  # before issue 13: 36.0 s, 20 fallbacks
            (0.19278030969123136, None, True, 31.8, 0),
        ],
    ),
}
LANDING_V3 = {  # re-pinned 2026-12-20 after edmd.max_scaled_norm (issue 18) raised the gated fit's ridge
    "times": (1.45, 2.685, 3.8850000000000002),
    "impacts": (0.022494078349144096, 0.02097843680960833, 0.021321539689551562),
    "min_pairwise_distance_m": 0.5617476712761142,
    "min_ground_barrier": 0.009914416727360088,
}


def _cfg(*overrides: str):
    from kcbf.config import load_config

    return load_config(["progress=false", "logger=none", *overrides])


def _check_close(got, want, tol: float, what: str) -> None:
    if want is None:
        assert got is None or (isinstance(got, float) and math.isnan(got)), f"{what}: {got} != None"
    elif isinstance(want, bool) or (isinstance(want, int) and tol == 0):
        assert got == want, f"{what}: {got} != {want}"
    else:
        assert abs(float(got) - float(want)) <= tol, f"{what}: {got} != {want} (+- {tol})"


@pytest.fixture(scope="module")
def demo_ckpt(tmp_path_factory):
    run = tmp_path_factory.mktemp("demo") / "train"
    metrics = pipeline.train(_cfg("experiment=dubins_obstacle"), run)
    return run / "controller.pt", metrics


def test_demo_training_is_reproduced(demo_ckpt):
    _, m = demo_ckpt
    for key, want in TRAIN.items():
        _check_close(m[key], want, 1e-9 if key != "bound_coverage" else 0.0, key)


@pytest.mark.parametrize("experiment", sorted(SCENARIOS))
def test_demo_scenarios_are_reproduced(demo_ckpt, tmp_path, experiment):
    ckpt, _ = demo_ckpt
    m = pipeline.evaluate(_cfg(f"experiment={experiment}", f"checkpoint={ckpt}"), tmp_path)
    for key, want in SCENARIOS[experiment].items():
        tol = STEP if key.startswith("time_") else DIST if isinstance(want, float) else 0
        _check_close(m[key], want, tol, f"{experiment}.{key}")
    assert m["collisions"] == 0 and m["goal_reached"]


@pytest.mark.parametrize("experiment", sorted(SWARMS))
def test_swarm_swaps_are_reproduced(demo_ckpt, tmp_path, experiment):
    ckpt, _ = demo_ckpt
    cfg = _cfg(f"experiment={experiment}", f"checkpoint={ckpt}", "scenario.animation=false")
    m = pipeline.evaluate(cfg, tmp_path)
    for key, want in SWARMS[experiment].items():
        tol = STEP if key.startswith("time_") else DIST if isinstance(want, float) else 0
        tol = 2 if key == "fallback_steps" else tol
        _check_close(m[key], want, tol, f"{experiment}.{key}")


@pytest.mark.parametrize("name", sorted(MC))
def test_monte_carlo_episodes_are_reproduced(demo_ckpt, tmp_path, name):
    ckpt, _ = demo_ckpt
    overrides, episodes = MC[name]
    s = pipeline.monte_carlo(_cfg(*overrides, f"checkpoint={ckpt}"), tmp_path, episodes=len(episodes))
    rows = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == len(episodes) and s["collision_rate"] == 0.0
    for e, (row, (d_pair, d_obs, done, t_done, fallbacks)) in enumerate(zip(rows, episodes, strict=True)):
        _check_close(row["min_pairwise_distance_m"], d_pair, DIST, f"{name}[{e}].min_pairwise_distance_m")
        if d_obs is not None:
            _check_close(row["min_obstacle_distance_m"], d_obs, DIST, f"{name}[{e}].min_obstacle_distance_m")
        assert row["all_completed"] is done and row["collisions"] == 0
        _check_close(row["time_to_complete_s"], t_done, STEP, f"{name}[{e}].time_to_complete_s")
        assert abs(row["fallback_steps"] - fallbacks) <= 2, f"{name}[{e}].fallback_steps"


@pytest.mark.slow
def test_landing_scenario_3_is_reproduced(tmp_path):
    """~4 min: the landing controller's training and scenario 3 (paper V.C, Fig. 2)."""
    pipeline.train(_cfg("experiment=quadrotor_landing"), tmp_path / "train")
    v3 = pipeline.evaluate(
        _cfg(
            "experiment=quadrotor_landing",
            "scenario.variant=3",
            f"checkpoint={tmp_path / 'train' / 'controller.pt'}",
        ),
        tmp_path / "eval",
    )
    assert v3["variant"] == 3 and v3["all_landed"] and v3["collisions"] == 0
    for q, (t, v) in enumerate(zip(LANDING_V3["times"], LANDING_V3["impacts"], strict=True)):
        _check_close(v3[f"q{q}_landing_time_s"], t, 0.005 + 1e-9, "landing_time_s")
        _check_close(v3[f"q{q}_impact_speed_m_s"], v, 1e-4, "impact_speed_m_s")
    _check_close(
        v3["min_pairwise_distance_m"], LANDING_V3["min_pairwise_distance_m"], DIST, "min_pair_distance"
    )
    _check_close(v3["min_ground_barrier"], LANDING_V3["min_ground_barrier"], DIST, "min_ground_barrier")
