"""Dictionaries phi: R^n -> R^D lifting the state; each contains the state so C_x is an exact selector."""

from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.dictionaries.eigenfunction import EigenfunctionDictionary, make_eigenfunction_dictionary
from kcbf.dictionaries.neural import NeuralDictionary
from kcbf.dictionaries.polytrig import PolyTrigDictionary, dubins_dictionary, monomial_dictionary
from kcbf.dictionaries.quadrotor import QuadrotorDictionary, quadrotor_dictionary

__all__ = ["Dictionary", "EigenfunctionDictionary", "GatedDictionary", "NeuralDictionary",
           "PolyTrigDictionary",
           "QuadrotorDictionary", "dubins_dictionary", "quadrotor_dictionary", "make_dictionary",
           "make_eigenfunction_dictionary",
           "monomial_dictionary", "LEARNED", "NAMES"]

NAMES = ("handcrafted", "monomial", "neural", "eigenfunction", "gated")
LEARNED = ("neural", "eigenfunction")  # trained by kcbf.koopman.trainer; the others are fitted in closed form


def make_dictionary(name: str, n: int, **kwargs) -> Dictionary:
    """Build a dictionary by config name.

    ``handcrafted`` (the paper's, system-specific; needs ``system``: a name or a system; quadrotor: optional
    ``variant`` 47 or 51), ``monomial``,
    ``gated`` (``base``: a closed-form dictionary config, ``coord``, ``edges``, ``width``: one block of the
    base per band of one coordinate, `kcbf.dictionaries.gated`),
    ``neural`` (optional ``lo``, ``hi``: the normalisation box) or ``eigenfunction`` (needs ``system`` and
    ``backup`` objects and ``Ts``, ``ts``: it linearises their closed loop; optional ``lo``, ``hi``).
    """
    if name == "handcrafted":
        system = kwargs.pop("system", None)
        system = getattr(system, "name", system)
        if system == "dubins":
            return dubins_dictionary()
        if system == "quadrotor":  # optional variant=47 | 51 (51: with the ground-effect terms)
            if n != 16:
                raise ValueError(f"dictionary.name=handcrafted: the quadrotor dictionaries need n = 16, "
                                 f"got {n}")
            return quadrotor_dictionary(**kwargs)
        raise ValueError(f"dictionary.name=handcrafted: no hand-crafted dictionary for system {system!r}")
    if name == "monomial":
        return monomial_dictionary(n, **kwargs)
    if name == "gated":  # base: a dictionary config ({name: ..., ...}); coord, edges, width
        base = dict(kwargs.pop("base", None) or {})
        if "name" not in base or base["name"] in ("gated",) + LEARNED:
            raise ValueError(
                "dictionary=gated: needs base: {name: handcrafted | monomial, ...} (closed-form blocks)"
            )
        kwargs.pop("fit_bands", None)  # used by the fit (kcbf.koopman.edmd.fit_gated), not by the lift
        system = kwargs.pop("system", None)
        bname = base.pop("name")
        if bname == "handcrafted":
            base["system"] = system
        try:
            return GatedDictionary(make_dictionary(bname, n, **base), **kwargs)
        except TypeError as exc:
            raise ValueError(f"dictionary=gated: {exc}") from exc
    if name == "neural":
        kwargs.pop("system", None)
        return NeuralDictionary(n, **kwargs)
    if name == "eigenfunction":
        system, backup = kwargs.pop("system", None), kwargs.pop("backup", None)
        if system is None or isinstance(system, str) or backup is None or not {"Ts", "ts"} <= kwargs.keys():
            raise ValueError("dictionary=eigenfunction: needs the system and backup objects and Ts, ts "
                             "(it linearises their closed loop)")
        return make_eigenfunction_dictionary(system, backup, **kwargs)
    raise ValueError(f"dictionary.name: unknown dictionary {name!r}; known: {', '.join(NAMES)}")
