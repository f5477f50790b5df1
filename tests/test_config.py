"""Every config option composes, and every group option builds its object."""

from __future__ import annotations

from pathlib import Path

import pytest
from _helpers import small_cfg

from kcbf import pipeline
from kcbf.config import CONF_DIR
from kcbf.dictionaries import make_dictionary
from kcbf.safety.barriers import obstacles_from_list

GROUPS = sorted(p.name for p in CONF_DIR.iterdir() if p.is_dir())


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def test_groups_present():
    for g in ("system", "backup", "data", "dictionary", "edmd", "bound", "filter", "scenario", "logger", "experiment"):
        assert g in GROUPS and _options(g), g


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_option_composes_and_builds(group, option):
    cfg = small_cfg(f"{group}={option}")
    system, backup = pipeline.make_world(cfg)
    pipeline.check_config(cfg)
    dc = dict(cfg.dictionary)
    name = dc.pop("name")
    if name == "handcrafted":
        dc["system"] = system.name
    d = make_dictionary(name, system.n, **dc)
    assert d.n == system.n
    system.symmetry(str(cfg.bound.symmetry))
    obstacles_from_list(list(cfg.scenario.obstacles))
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
