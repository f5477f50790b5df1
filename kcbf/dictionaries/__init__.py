"""Dictionaries phi: R^n -> R^D lifting the state; each contains the state so C_x is an exact selector.
A config names one through its factory (`kcbf.dictionaries.factories`, ``dictionary._target_``)."""

from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.eigenfunction import EigenfunctionDictionary, make_eigenfunction_dictionary
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.dictionaries.neural import NeuralDictionary
from kcbf.dictionaries.polytrig import PolyTrigDictionary, dubins_dictionary, monomial_dictionary
from kcbf.dictionaries.quadrotor import QuadrotorDictionary, quadrotor_dictionary

__all__ = [
    "Dictionary",
    "EigenfunctionDictionary",
    "GatedDictionary",
    "NeuralDictionary",
    "PolyTrigDictionary",
    "QuadrotorDictionary",
    "dubins_dictionary",
    "make_eigenfunction_dictionary",
    "monomial_dictionary",
    "quadrotor_dictionary",
]
