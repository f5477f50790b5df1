"""The task side of a run, built from the config: the system (the world simulator), its backup policy, and
the controller checkpoint checked against them."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from omegaconf import DictConfig

from kcbf._imports import class_path
from kcbf.export import CheckpointError, Controller, load_controller, read_checkpoint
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


def load_checked_controller(
    cfg: DictConfig, path: str, world: ControlAffineSystem | None = None
) -> Controller:
    """Load a checkpoint for the world of a config.

    Its system and backup must be the classes that ``system._target_`` and ``backup._target_`` name; they are
    compared with the checkpoint's record BEFORE anything is imported, so a checkpoint can make kcbf import
    only what the config names (a user's classes), kcbf's own, and nothing else (a dictionary class from
    outside kcbf: load it in Python with ``kcbf.load_controller(path, allow_imports=True)``). When the
    checkpoint's system options differ from the world's, the run logs a warning: the world then simulates
    another system than the model was trained for (on purpose, or not).

    Args:
        cfg: the composed config.
        path: the checkpoint file.
        world: the world's system (default: built from `cfg`).

    Returns:
        The controller.

    Raises:
        CheckpointError: a damaged checkpoint, or one trained for other classes than the config names.
    """
    wanted = {
        "system": class_path(target_of(cfg.system, "system")),
        "backup": class_path(target_of(cfg.backup, "backup")),
    }
    record = read_checkpoint(path).get("components", {})
    for key, cls in wanted.items():
        got = (record.get(key) or {}).get("class")
        if got != cls:
            name = (record.get(key) or {}).get("name", "?")
            raise CheckpointError(
                f"checkpoint {path}: trained for {key} {got} ({name}), the config names {cls} "
                f"({key}._target_); pass the {key} it was trained with (e.g. experiment=..., or "
                f"{key}._target_=...)"
            )
    dictionary = (record.get("dictionary") or {}).get("class", "")
    if not str(dictionary).startswith("kcbf."):
        raise CheckpointError(
            f"checkpoint {path}: its dictionary class {dictionary} is not part of kcbf; the command line "
            f"imports only the classes its config names: load it in Python with "
            f"kcbf.load_controller(path, allow_imports=True)"
        )
    ctrl = load_controller(path, allow_imports=True)  # imports only the classes checked above
    system = world if world is not None else make_world(cfg)[0]
    if system.config() != ctrl.system.config():
        mine, theirs = system.config(), ctrl.system.config()
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        log.warning(
            "the configured system differs from the checkpoint's in %s: the world simulates another system "
            "than the model was trained for",
            ", ".join(diff),
        )
    return ctrl
