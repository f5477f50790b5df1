"""Every config option composes, and every group option builds its object through its ``_target_``."""

from __future__ import annotations

from pathlib import Path

import pytest
from _helpers import small_cfg
from omegaconf import OmegaConf

from kcbf import pipeline
from kcbf.config import CONF_DIR
from kcbf.pipeline.plugins import target_of
from kcbf.pipeline.scenarios import Scenario, make_scenario

GROUPS = sorted(p.name for p in CONF_DIR.iterdir() if p.is_dir())
PLUGIN_GROUPS = ("system", "backup", "dictionary", "filter", "scenario")


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def test_groups_present():
    for g in (
        "system",
        "backup",
        "data",
        "dictionary",
        "edmd",
        "bound",
        "filter",
        "scenario",
        "logger",
        "experiment",
    ):
        assert g in GROUPS and _options(g), g


@pytest.mark.parametrize("group", PLUGIN_GROUPS)
def test_plugin_options_carry_a_target(group):
    for option in _options(group):
        node = OmegaConf.load(CONF_DIR / group / f"{option}.yaml")
        if "defaults" in node and "_target_" not in node:  # extends another option of the group
            continue
        assert isinstance(target_of(node, group), type) or callable(target_of(node, group)), option


# options that belong to another system than the default Dubins car are composed with their experiment
PAIRED = {
    ("system", "linear"): ["experiment=linear_oscillator"],
    ("system", "slow_manifold"): ["experiment=slow_manifold"],
}
_QUAD = {
    "system": "quadrotor",
    "backup": "hover_pd",
    "data": "quadrotor_box",
    "dictionary": "quadrotor47",
    "bound.symmetry": "translation_xy",
    "horizon": "100",
    "scenario": "landing",
    "filter": "landing",
}


def _quad(group: str, **extra: str) -> list[str]:
    return [f"{k}={v}" for k, v in {**_QUAD, **extra}.items() if k != group]


PAIRED.update(
    {
        ("system", "quadrotor"): _quad("system"),
        ("backup", "hover_pd"): _quad("backup"),
        ("system", "quadrotor_ground_effect"): _quad("system", dictionary="quadrotor51"),
        ("dictionary", "quadrotor47"): _quad("dictionary"),
        ("dictionary", "quadrotor51"): _quad("dictionary", system="quadrotor_ground_effect"),
        ("dictionary", "quadrotor47_gated"): _quad("dictionary"),
        ("filter", "landing"): ["experiment=quadrotor_landing"],
        ("filter", "swarm"): ["experiment=dubins_swarm"],
        ("scenario", "landing"): ["experiment=quadrotor_landing"],
        ("scenario", "quadrotor_swap"): ["experiment=quadrotor_landing"],
        ("scenario", "swarm"): ["experiment=dubins_swarm"],
        ("scenario", "obstacles"): [
            "scenario.start=[0,0,0.1,0]",
            "scenario.goal=[1,0]",
            "scenario.duration=5",
            "scenario.legacy._target_=kcbf.legacy.GoToGoalAndReturn",
        ],
    }
)
for _o in _options("data"):
    _d = OmegaConf.load(CONF_DIR / "data" / f"{_o}.yaml")
    if _d.get("for_system") == "quadrotor":  # recorded logs hold at most 100 samples: a shorter horizon
        PAIRED[("data", _o)] = _quad("data", **({"horizon": "50"} if _d.path else {}))
    elif _d.get("for_system") in ("linear", "slow_manifold"):
        PAIRED[("data", _o)] = [
            {"linear": "experiment=linear_oscillator", "slow_manifold": "experiment=slow_manifold"}[
                _d.for_system
            ]
        ]


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_option_composes_and_builds(group, option):
    cfg = small_cfg(f"{group}={option}", *PAIRED.get((group, option), []))
    system, backup = pipeline.make_world(cfg)
    pipeline.check_config(cfg)
    if cfg.dictionary._target_.endswith("eigenfunction") and system.name == "dubins":
        with pytest.raises(ValueError, match="not differentiable at its equilibrium"):
            pipeline.build_dictionary(cfg, system, backup)  # brake-and-turn is not smooth at v = 0
        return
    d = pipeline.build_dictionary(cfg, system, backup)
    assert d.n == system.n
    system.symmetry(str(cfg.bound.symmetry))
    if cfg.data.get("for_system") is not None:
        assert cfg.data.for_system == system.name
    if system.name not in ("dubins", "quadrotor"):  # the smooth test systems are train-only (no scenario)
        return
    scenario = make_scenario(cfg)
    assert isinstance(scenario, Scenario)
    scenario.check(system)
    scenario.filter_class(cfg.filter)
    assert scenario.variants()


def test_experiments_set_the_paper_parameters():
    c = small_cfg("experiment=dubins_obstacle")
    assert (
        list(c.scenario.obstacles) == [[0.5, 0.0, 0.05]]
        and c.filter.alpha == 2.0
        and c.scenario.duration == 10
    )
    c = small_cfg("experiment=dubins_robotarium")
    assert list(c.scenario.obstacles) == [[0.0, 0.0, 0.2]] and c.filter.alpha == 1.1
    assert Path(small_cfg("experiment=dubins_reference").data.path).name == "dubin_train_data.mat"
    c = small_cfg("experiment=dubins_swarm")
    assert c.filter.alpha == 1.1 and c.filter.pair_alpha == 1.1 and c.filter._target_.endswith("CBFFilter")


def test_unknown_option_is_rejected():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="dictionary"):
        small_cfg("dictionary=wavelets")
