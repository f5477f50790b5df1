"""Task side: control-affine dynamics as batched torch functions."""

from kcbf.systems.base import ControlAffineSystem
from kcbf.systems.dubins import DubinsCar
from kcbf.systems.linear import LinearSystem, SlowManifold
from kcbf.systems.quadrotor import Quadrotor
from kcbf.systems.symmetry import NoSymmetry, SE2Symmetry, Symmetry, TranslationSymmetry

__all__ = [
    "ControlAffineSystem",
    "DubinsCar",
    "LinearSystem",
    "Quadrotor",
    "SlowManifold",
    "NoSymmetry",
    "SE2Symmetry",
    "Symmetry",
    "TranslationSymmetry",
]
