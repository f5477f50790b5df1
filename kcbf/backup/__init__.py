"""Backup policies pi(x) whose closed loop the Koopman model learns."""

from kcbf.backup.base import BackupPolicy
from kcbf.backup.dubins import BrakeAndTurn
from kcbf.backup.linear import LinearFeedback
from kcbf.backup.quadrotor import HoverPD

__all__ = ["BackupPolicy", "BrakeAndTurn", "HoverPD", "LinearFeedback"]
