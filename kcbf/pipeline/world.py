"""The task side of a run, built from the config: the system (the world simulator), its backup policy, and
the controller checkpoint checked against them."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from omegaconf import DictConfig

from kcbf.export import CheckpointError, Controller, load_controller
from kcbf.pipeline.plugins import build, spec, target_of

if TYPE_CHECKING:
    from kcbf.backup.base import BackupPolicy
    from kcbf.systems.base import ControlAffineSystem

log = logging.getLogger(__name__)


def make_world(cfg: DictConfig) -> tuple[ControlAffineSystem, BackupPolicy]:
    """The system and backup policy of `cfg.system` and `cfg.backup` (`kcbf.pipeline.plugins`).

    Args:
        cfg: the composed config.

    Returns:
        (system, backup): the system built as ``System(**system options)``, the backup as
        ``Backup(system, **backup options)``.

    Raises:
        ValueError: a class that cannot be built from its options, a system without integer n and m.
    """
    system = build(cfg.system, "system")
    for attr in ("n", "m"):
        if not isinstance(getattr(system, attr, None), int):
            raise ValueError(
                f"system: {type(system).__name__} must declare its integer dimension `{attr}` "
                f"(kcbf.systems.base.ControlAffineSystem)"
            )
    backup = build(cfg.backup, "backup", system)
    return system, backup


def world_specs(cfg: DictConfig, system: ControlAffineSystem, backup: BackupPolicy) -> dict:
    """What the checkpoint records of the world's components: class path and constructor options."""
    return {"system": spec(system, cfg.system), "backup": spec(backup, cfg.backup)}


def load_checked_controller(cfg: DictConfig, path: str) -> Controller:
    """Load a checkpoint for the world of a config.

    Its system and backup must be the classes that `cfg.system._target_` and `cfg.backup._target_` name (a
    user's classes are imported because the config names them). When the checkpoint's system options differ
    from the config's, the run logs a warning: the world then simulates another system than the model was
    trained for (on purpose, or not).

    Args:
        cfg: the composed config.
        path: the checkpoint file.

    Returns:
        The controller.

    Raises:
        CheckpointError: a damaged checkpoint, or one trained for other classes than the config names.
    """
    sys_cls, bk_cls = target_of(cfg.system, "system"), target_of(cfg.backup, "backup")
    ctrl = load_controller(path, allow_imports=True)
    for key, cls, obj in (("system", sys_cls, ctrl.system), ("backup", bk_cls, ctrl.backup)):
        if not isinstance(obj, cls) or type(obj) is not cls:
            raise CheckpointError(
                f"checkpoint {path}: trained for {key} {type(obj).__module__}.{type(obj).__qualname__} "
                f"({getattr(obj, 'name', '?')}), the config names {cls.__module__}.{cls.__qualname__} "
                f"({key}._target_); pass the {key} it was trained with (e.g. experiment=..., or "
                f"{key}._target_=...)"
            )
    system, _ = make_world(cfg)
    if hasattr(system, "config") and system.config() != ctrl.system.config():
        diff = sorted(
            k
            for k in set(system.config()) | set(ctrl.system.config())
            if system.config().get(k) != ctrl.system.config().get(k)
        )
        log.warning(
            "the configured system differs from the checkpoint's in %s: the world simulates another "
            "system than the model was trained for",
            ", ".join(diff),
        )
    return ctrl
