"""Every config option composes, and every group option builds its object."""

from __future__ import annotations

from pathlib import Path

import pytest
from _helpers import small_cfg
from omegaconf import OmegaConf

from kcbf import pipeline, pipeline_landing
from kcbf.config import CONF_DIR
from kcbf.safety.barriers import obstacles_from_list

GROUPS = sorted(p.name for p in CONF_DIR.iterdir() if p.is_dir())


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def test_groups_present():
    for g in ("system", "backup", "data", "dictionary", "edmd", "bound", "filter", "scenario", "logger", "experiment"):
        assert g in GROUPS and _options(g), g


# options that belong to another system than the default Dubins car are composed with their experiment
PAIRED = {("system", "linear"): ["experiment=linear_oscillator"],
          ("system", "slow_manifold"): ["experiment=slow_manifold"]}
# quadrotor options (issue 7) compose with the quadrotor's companion options until its experiment exists
# (never with another option of their own group); a data option names the system option it is for in a
# `system:` key
_QUAD = {"system": "quadrotor", "backup": "hover_pd", "data": "quadrotor_box", "dictionary": "quadrotor47",
         "bound.symmetry": "translation_xy", "horizon": "100"}


def _quad(group: str, **extra: str) -> list[str]:
    return [f"{k}={v}" for k, v in {**_QUAD, **extra}.items() if k != group]


PAIRED.update({("system", "quadrotor"): _quad("system"), ("backup", "hover_pd"): _quad("backup"),
               ("system", "quadrotor_ground_effect"): _quad("system", dictionary="quadrotor51"),
               ("dictionary", "quadrotor47"): _quad("dictionary"),
               ("dictionary", "quadrotor51"): _quad("dictionary", system="quadrotor_ground_effect")})
PAIRED[("scenario", "landing")] = ["experiment=quadrotor_landing"]
PAIRED[("scenario", "quadrotor_swap")] = ["experiment=quadrotor_landing"]
for _o in _options("data"):
    _d = OmegaConf.load(CONF_DIR / "data" / f"{_o}.yaml")
    if _d.get("system") is not None:  # recorded logs hold at most 100 samples: a shorter horizon
        PAIRED[("data", _o)] = _quad("data", system=str(_d.system), **({"horizon": "50"} if _d.path else {}))


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_option_composes_and_builds(group, option):
    cfg = small_cfg(f"{group}={option}", *PAIRED.get((group, option), []))
    system, backup = pipeline.make_world(cfg)
    pipeline.check_config(cfg)
    if cfg.dictionary.name == "eigenfunction" and system.name == "dubins":
        with pytest.raises(ValueError, match="not differentiable at its equilibrium"):
            pipeline.build_dictionary(cfg, system, backup)  # brake-and-turn is not smooth at v = 0
        return
    d = pipeline.build_dictionary(cfg, system, backup)
    assert d.n == system.n
    system.symmetry(str(cfg.bound.symmetry))
    if pipeline_landing.is_landing(cfg):  # quadrotors landing: hovering starts, variants 1-3
        import torch

        from kcbf.controllers.quadrotor import LandingPD
        from kcbf.sim.landing import hover_starts

        starts = hover_starts(system, OmegaConf.to_container(cfg.scenario.starts))
        assert starts.shape[1] == 16 and set(pipeline_landing._variants(cfg)) <= {1, 2, 3}
        LandingPD(system, **OmegaConf.to_container(cfg.scenario.legacy)).policy(torch.from_numpy(starts))
        return
    if system.name != "dubins":  # the smooth test systems are train-only (no filter scenario)
        return
    obstacles_from_list(list(cfg.scenario.obstacles))
    if pipeline.is_swarm(cfg):  # multi-agent: starts and goals come from the swap layout
        starts, goals, _ = pipeline.swarm_layout(cfg)
        assert starts.shape == (int(cfg.scenario.n_agents), system.n) and goals.shape == (starts.shape[0], 2)
    else:
        assert len(cfg.scenario.start) == system.n
    assert float(cfg.filter.alpha) > 0


def test_experiments_set_the_paper_parameters():
    c = small_cfg("experiment=dubins_obstacle")
    assert list(c.scenario.obstacles) == [[0.5, 0.0, 0.05]] and c.filter.alpha == 2.0 and c.scenario.duration == 10
    c = small_cfg("experiment=dubins_robotarium")
    assert list(c.scenario.obstacles) == [[0.0, 0.0, 0.2]] and c.filter.alpha == 1.1
    assert Path(small_cfg("experiment=dubins_reference").data.path).name == "dubin_train_data.mat"


def test_unknown_option_is_rejected():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="dictionary"):
        small_cfg("dictionary=wavelets")
