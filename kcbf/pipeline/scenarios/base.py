"""The scenario plug-in interface: a closed-loop evaluation task (task side), named by ``scenario._target_``.

A scenario knows where the robots start, what their legacy controllers want, what must not be hit and how
success is measured; the pipeline (`kcbf.pipeline.evaluate`, `kcbf.pipeline.monte_carlo`) only calls:

    check(system)                         refuse a system the scenario is not written for (naming the key)
    variants()                            the episodes one evaluation runs (landing: 1, 2, 3; default [None])
    build_filter(ctrl, world, filter_cfg, variant)    the safety filter of `filter_cfg` for this scenario
    run(ctrl, world, filt, variant, rng, noise, record, progress) -> Episode (flat metrics + rollout arrays)
    write(run_dir, episodes, writer)      rollout files and figures
    objective(metrics)                    the number a sweeper optimises
    summarize(rows)                       a Monte Carlo summary of many episodes' metrics
    train_report(ctrl, system, seed)      optional: a check the training run reports (None: nothing)

A scenario is built as ``Scenario(**options)`` from its config node. Filters are configured by kind: the
node ``filter`` names a filter class (``_target_``) whose ``kind`` must be one the scenario runs
(`filter_kinds`), and every option the class does not take is refused at start.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from omegaconf import DictConfig

from kcbf.pipeline.plugins import check_kwargs, kwargs_of, target_of

if TYPE_CHECKING:
    from kcbf.export import Controller
    from kcbf.systems.base import ControlAffineSystem


@dataclass
class Episode:
    """One closed-loop run.

    Attributes:
        metrics: a flat dict (numbers, flags, short strings; a missing time is NaN, null in JSON).
        arrays: what its rollout file holds ({name: array}).
        rollout: the simulator's record (for figures), or None.
    """

    metrics: dict
    arrays: dict = field(default_factory=dict)
    rollout: Any = None


class Scenario(abc.ABC):
    """Base of the scenario plug-ins (module docstring).

    Attributes:
        name: a label for metrics and figures.
        for_system: the `name` of the system the scenario's numbers are written for, or None (any system
            with position coordinates). A run with another system is refused naming ``scenario``.
        filter_kinds: the filter kinds it runs ("robust", "swarm", "landing").
        filter_consumes: filter options the scenario uses itself (not passed to the filter class).
        trains_without_checkpoint: eval.py without checkpoint= first trains one into <run>/train.
    """

    name: str = "scenario"
    report_name: str = "scenario_report"  # the key of `train_report`'s result in train_metrics.json
    for_system: str | None = None
    filter_kinds: tuple[str, ...] = ()
    filter_consumes: tuple[str, ...] = ()
    trains_without_checkpoint: bool = False

    def check(self, system: ControlAffineSystem) -> None:
        """Refuse a system this scenario is not written for.

        Args:
            system: the run's (world) system.

        Raises:
            ValueError: naming ``scenario``: another system than `for_system`, or one without position
                coordinates.
        """
        if self.for_system is not None and system.name != self.for_system:
            raise ValueError(
                f"scenario: {self.name} is written for system {self.for_system!r} (its start, goal and "
                f"legacy controller are in that system's coordinates), not {system.name!r}; use a "
                f"scenario for it (e.g. scenario=obstacles with scenario.start, scenario.goal and "
                f"scenario.legacy._target_), or set scenario.for_system=null if it fits"
            )
        if not tuple(system.position_coords):
            raise ValueError(
                f"scenario: {self.name} needs a system with position coordinates; {system.name} "
                f"declares none (position_coords)"
            )

    def variants(self) -> list:
        """The episodes one evaluation runs (their keys in metrics.json when there are several; default
        [None])."""
        return [None]

    def filter_class(self, filter_cfg: DictConfig) -> type:
        """The filter class a config node names, checked to be of a kind this scenario runs.

        Args:
            filter_cfg: the `filter` config node (its ``_target_``).

        Returns:
            The class.

        Raises:
            ValueError: a filter of a kind not in `filter_kinds`.
        """
        cls = target_of(filter_cfg, "filter")
        kind = getattr(cls, "kind", None)
        if kind not in self.filter_kinds:
            raise ValueError(
                f"filter: {cls.__module__}.{cls.__qualname__} is a filter of kind {kind!r}; scenario "
                f"{self.name} runs {' or '.join(self.filter_kinds)} (filter="
                f"{self.filter_kinds[0]})"
            )
        return cls

    def make_filter(self, filter_cfg: DictConfig, **provided: Any) -> Any:
        """Build the filter a config node names.

        Args:
            filter_cfg: the `filter` config node: its class and options (less `filter_consumes`).
            **provided: the scenario's own arguments (controller, obstacles, agents, ...).

        Returns:
            The filter.

        Raises:
            ValueError: an option the class does not take, naming its key.
        """
        cls = self.filter_class(filter_cfg)
        options = {k: v for k, v in kwargs_of(filter_cfg).items() if k not in self.filter_consumes}
        check_kwargs(cls, options, "filter", provided=list(provided))
        return cls(**provided, **options)

    @abc.abstractmethod
    def build_filter(
        self, ctrl: Controller, world: ControlAffineSystem, filter_cfg: DictConfig, variant: Any = None
    ) -> Any:
        """The safety filter for one episode.

        Args:
            ctrl: the controller.
            world: the world system.
            filter_cfg: the `filter` config node.
            variant: one of `variants()`.

        Returns:
            The filter, or None: the legacy controller alone (where the variant says so).
        """

    @abc.abstractmethod
    def run(
        self,
        ctrl: Controller,
        world: ControlAffineSystem,
        filt: Any,
        variant: Any = None,
        rng: np.random.Generator | None = None,
        noise: dict | None = None,
        record: bool = True,
        progress: bool = False,
    ) -> Episode:
        """One episode in the world simulator.

        Args:
            ctrl: the controller.
            world: the world system.
            filt: the filter (`build_filter`), or None: unfiltered.
            variant: one of `variants()`.
            rng: the generator of the start perturbation (Monte Carlo).
            noise: the start perturbation (``mc.start_noise``), or None.
            record: keep the predictions for the rollout file.
            progress: show a progress bar.

        Returns:
            The episode: flat metrics computed from the true states, rollout arrays.
        """

    @abc.abstractmethod
    def write(self, run_dir: Path, episodes: dict, writer: Any = None) -> None:
        """Write the rollout files and figures of an evaluation.

        Args:
            run_dir: the run folder.
            episodes: {variant: Episode}.
            writer: a TensorBoard `SummaryWriter` for the figures, or None.
        """

    def objective(self, metrics: dict) -> float:
        """What a sweeper optimises for an episode's metrics (default: the minimum true barrier)."""
        return float(metrics.get("min_true_barrier", math.nan))

    def summarize(self, rows: list[dict]) -> dict:
        """A Monte Carlo summary.

        Args:
            rows: the episodes' metrics.

        Returns:
            Collisions, completion, fallbacks and the distribution (`distribution`) of every distance metric.
        """
        coll = [int(r.get("collisions", 0)) for r in rows]
        done = [bool(r.get("all_completed", r.get("goal_reached", False))) for r in rows]
        out = {
            "collision_episodes": int(sum(c > 0 for c in coll)),
            "collision_rate": float(np.mean([c > 0 for c in coll])),
            "completion_rate": float(np.mean(done)),
            "fallback_steps_total": int(sum(int(r.get("fallback_steps", 0)) for r in rows)),
        }
        for key in sorted({k for r in rows for k in r if k.endswith("_distance_m")}):
            out[key] = distribution(r.get(key) for r in rows)
        return out

    def summary_table(self, summary: dict) -> str:
        """A markdown rendering of a Monte Carlo summary (`summary.md`; default: its scalars)."""
        from kcbf.pipeline.common import format_table

        return format_table({k: v for k, v in summary.items() if not isinstance(v, (dict, list))})

    def mc_key(self, metrics: dict) -> float:
        """Monte Carlo ranks episodes by this to keep the worst one (smaller is worse): the objective."""
        return self.objective(metrics)

    def write_monte_carlo(self, run_dir: Path, rows: list[dict], worst: tuple[int, Episode]) -> None:
        """Write the figures of a Monte Carlo run (default: none).

        Args:
            run_dir: the run folder.
            rows: the episodes' metrics.
            worst: (episode index, Episode) of the episode with the smallest `mc_key`.
        """
        return None

    def train_report(self, ctrl: Controller, system: ControlAffineSystem, seed: int) -> dict | None:
        """A check of the trained controller that the training run reports (`report_name` in
        train_metrics.json); a scenario that does not override it adds nothing to training runs.

        Args:
            ctrl: the trained controller.
            system: the run's system.
            seed: the run's seed.

        Returns:
            The report's metrics, or None (the default).
        """
        return None


def certificate_metrics(filt) -> dict:
    """What an episode's certificate was (`kcbf.bounds.kinds`): the filter's kind ("none" unfiltered) and
    the kind it was required to have (`filter.require`, None: any)."""
    return {
        "certificate_kind": getattr(filt, "certificate", "none") if filt is not None else "none",
        "certificate_required": getattr(filt, "require", None),
    }


def distribution(values: Iterable[float | None]) -> dict:
    """min / p5 / median / max of the finite numbers among `values` ({} when there are none)."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if not a.size:
        return {}
    return {
        "min": float(a.min()),
        "p5": float(np.percentile(a, 5)),
        "median": float(np.median(a)),
        "max": float(a.max()),
    }


def perturb_starts(
    starts: np.ndarray,
    rng: np.random.Generator,
    noise: dict,
    position: Sequence[int] = (0, 1),
    periodic: Sequence[int] = (),
    name: str = "the system",
) -> np.ndarray:
    """Perturbed starts (Monte Carlo).

    Args:
        starts: (N, n) starts.
        rng: the generator drawn from.
        noise: ``mc.start_noise``: ``position`` the radius of a uniform disc added to the coordinates
            `position`, ``heading`` the half-width of a uniform perturbation of the `periodic` coordinates.
        position: the two position coordinates.
        periodic: the periodic (heading) coordinates.
        name: the system's name, for messages.

    Returns:
        (N, n) perturbed starts.

    Raises:
        ValueError: an unknown noise key, or a heading perturbation without periodic coordinates.
    """
    unknown = sorted(set(noise) - {"position", "heading"})
    if unknown:
        raise ValueError(f"mc.start_noise.{unknown[0]}: unknown; known: position, heading")
    out = np.array(starts, dtype=np.float64)
    pos, per = list(position)[:2], list(periodic)
    r, h = float(noise.get("position", 0.0)), float(noise.get("heading", 0.0))
    if h and not per:
        raise ValueError(
            f"mc.start_noise.heading: {name} has no periodic (heading) coordinate; set "
            f"mc.start_noise.heading=0"
        )
    for i in range(out.shape[0]):
        if r:
            rad, ang = r * math.sqrt(rng.uniform()), rng.uniform(0.0, 2 * math.pi)
            out[i, pos] += rad * np.array([math.cos(ang), math.sin(ang)])[: len(pos)]
        if h:
            out[i, per] += rng.uniform(-h, h, len(per))
    return out
