"""Scenario plug-ins (`base.Scenario`): the generic obstacle course, the swarm swap, the landing."""

from __future__ import annotations

from omegaconf import DictConfig

from kcbf.pipeline.plugins import build, target_of
from kcbf.pipeline.scenarios.base import Episode, Scenario
from kcbf.pipeline.scenarios.landing import Landing
from kcbf.pipeline.scenarios.obstacles import ObstacleCourse
from kcbf.pipeline.scenarios.swarm import SwarmSwap

__all__ = [
    "Episode",
    "Landing",
    "ObstacleCourse",
    "Scenario",
    "SwarmSwap",
    "make_scenario",
    "reporting_scenario",
]


def make_scenario(cfg: DictConfig) -> Scenario:
    """The scenario of `cfg.scenario` (``_target_``: a `Scenario` class), built with its options."""
    scenario = build(cfg.scenario, "scenario")
    if not isinstance(scenario, Scenario):
        raise ValueError(
            f"scenario: {cfg.scenario._target_} built a {type(scenario).__name__}, not a "
            f"kcbf.pipeline.scenarios.Scenario"
        )
    return scenario


def reporting_scenario(cfg: DictConfig) -> Scenario | None:
    """The configured scenario when it adds a check to training runs (`Scenario.train_report`), else None
    (a training run does not need the scenario's options, which may be left for eval.py to fill in)."""
    node = cfg.get("scenario")
    if node is None:
        return None
    cls = target_of(node, "scenario")
    if getattr(cls, "train_report", Scenario.train_report) is Scenario.train_report:
        return None
    return make_scenario(cfg)
