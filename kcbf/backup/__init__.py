"""Backup policies pi(x) whose closed loop the Koopman model learns."""

from kcbf.backup.base import BackupPolicy
from kcbf.backup.dubins import BrakeAndTurn
from kcbf.backup.linear import LinearFeedback
from kcbf.backup.quadrotor import HoverPD

BACKUPS = {"brake_and_turn": BrakeAndTurn, "linear_feedback": LinearFeedback, "hover_pd": HoverPD}


def make_backup(name: str, system, **kwargs) -> BackupPolicy:
    if name not in BACKUPS:
        raise ValueError(f"backup.name: unknown backup policy {name!r}; known: {sorted(BACKUPS)}")
    return BACKUPS[name](system, **kwargs)


__all__ = ["BackupPolicy", "BrakeAndTurn", "HoverPD", "LinearFeedback", "BACKUPS", "make_backup"]
