"""Certified k-step prediction error bounds (Proposition 2, corrected and made usable; SPEC §1.4)."""

from kcbf.bounds.error_bound import ErrorBound
from kcbf.bounds.flow_gain import estimate_flow_gain

__all__ = ["ErrorBound", "estimate_flow_gain"]
