"""Dictionaries phi: R^n -> R^D lifting the state; each contains the state so C_x is an exact selector."""

from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.polytrig import PolyTrigDictionary, dubins_dictionary, monomial_dictionary

__all__ = ["Dictionary", "PolyTrigDictionary", "dubins_dictionary", "monomial_dictionary", "make_dictionary"]


def make_dictionary(name: str, n: int, **kwargs) -> Dictionary:
    """Build a dictionary by config name: ``handcrafted`` (the paper's, system-specific) or ``monomial``."""
    if name == "handcrafted":
        system = kwargs.pop("system", None)
        if system == "dubins":
            return dubins_dictionary()
        raise ValueError(f"dictionary.name=handcrafted: no hand-crafted dictionary for system {system!r}")
    if name == "monomial":
        return monomial_dictionary(n, **kwargs)
    raise ValueError(f"dictionary.name: unknown dictionary {name!r}; known: handcrafted, monomial")
