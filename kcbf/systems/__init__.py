"""Task side: control-affine dynamics as batched torch functions."""

from kcbf.systems.base import ControlAffineSystem
from kcbf.systems.dubins import DubinsCar
from kcbf.systems.linear import LinearSystem, SlowManifold
from kcbf.systems.quadrotor import Quadrotor
from kcbf.systems.symmetry import NoSymmetry, SE2Symmetry, Symmetry, TranslationSymmetry

SYSTEMS = {"dubins": DubinsCar, "linear": LinearSystem, "slow_manifold": SlowManifold, "quadrotor": Quadrotor}


def make_system(name: str, **kwargs) -> ControlAffineSystem:
    """Build a system by registry name (``dubins``, ``linear``, ``slow_manifold``, ``quadrotor``)."""
    if name not in SYSTEMS:
        raise ValueError(f"system.name: unknown system {name!r}; known: {sorted(SYSTEMS)}")
    return SYSTEMS[name](**kwargs)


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
    "SYSTEMS",
    "make_system",
]
