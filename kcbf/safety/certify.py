"""The safety invariant of every kcbf filter, written down once.

Every filter (`RobustCBFFilter`, `DecentralisedCBFFilter`, `LandingCBFFilter`) keeps it at every control step,
whatever options it was built with:

    The QP's input is applied (``info.fallback = False``) only when
      1. every true barrier at the MEASURED state is >= 0 (obstacles, other agents, the ground),
      2. every robust barrier of the predicted backup is >= 0, at k = 0 (the prediction of the present; its
         error radius is 0) and at every k of the horizon (the backup from here is certified safe),
      3. the prediction, its sensitivity and every error radius the rows use are finite, and
      4. the solver's input meets every constraint row a_i u >= b_i up to a tolerance RELATIVE to the row's
         own scale, a_i u - b_i >= -slack_tol (|a_i| . |u| + |b_i|) (`rows_met`; the input checked is the
         one that is applied, after clipping to the input box).
    Otherwise the filter applies the backup input pi(x), clipped to the input box, with
    ``info.fallback = True`` and ``info.reason`` saying why.

Why relative: the rows are CBF conditions grad h Q g (u - pi) + alpha h >= 0, so the slack a QP needs to
accept an uncertified state scales with alpha |h|. An absolute tolerance (say 1e-6) lets a small alpha
(1e-9) certify a state that is already in collision: the slack it would need, alpha |h|, is below the
tolerance. Condition 1 closes that gap for the present; condition 4 for the rows of the predicted future.
Why condition 2 over the whole horizon: with a robust barrier h < 0 at some k a CBF row can still be met by
an input that pushes h up, but nothing then certifies that the backup recovers in time; only a certified
backup trajectory is a certificate (in the seeded paper experiments no certified step ever had h < 0).

What the options may be is checked at construction (`number`, `flag`, `slack_tolerance`): a wrong value
raises ValueError naming the config key (``filter.slack_tol`` ...), never at the first call, never silently.

Nominal inputs are only required to be finite. One that lies farther outside the input box than
`NOMINAL_REACH` box widths is moved along its own direction to that distance (`bounded_nominal`) before
the QP: the solution of min ||u - u0||^2 over a polytope inside the box stops changing once u0 is far
enough along a ray, so this changes nothing but the rounding, and it keeps u0 = 1e20 from swamping the
solver (the answer equals the answer for 1e3 when both are beyond the reach).
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from kcbf import _jit
from kcbf.safety import kernels

# A nominal input farther than this many (largest) box widths outside the box is moved back to that distance.
NOMINAL_REACH = 100.0
# The largest relative row tolerance a filter accepts: beyond it a "solution" would not be one.
MAX_SLACK_TOL = 1e-3
OUTSIDE_REGION = (
    "state outside the certified region of the error bound (the backup's region, or a periodic "
    "coordinate beyond kcbf.export.PERIODIC_RANGE periods)"
)


def number(
    key: str,
    value,
    *,
    low: float | None = None,
    low_open: bool = False,
    high: float | None = None,
    integer: bool = False,
) -> float:
    """A numeric option: a real number (not a bool or a string), finite, within [low, high] (low excluded
    when `low_open`), an integer when `integer`. Returns it as float (int when `integer`).

    Raises:
        ValueError: naming `key`, the value and what it must be.
    """
    what = "an integer" if integer else "a number"
    if low is not None:
        what += f" {'>' if low_open else '>='} {low:g}"
    if high is not None:
        what += f"{' and' if low is not None else ''} <= {high:g}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Real, np.integer, np.floating)):
        raise ValueError(f"{key}: must be {what}, got {value!r} ({type(value).__name__})")
    v = float(value)
    bad = not math.isfinite(v)
    bad |= integer and v != int(v)
    bad |= low is not None and (v <= low if low_open else v < low)
    bad |= high is not None and v > high
    if bad:
        raise ValueError(f"{key}: must be {what}, got {value!r}")
    return int(v) if integer else v


def flag(key: str, value) -> bool:
    """A yes/no option: exactly True or False (a string such as "false" is refused: bool("false") is True)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{key}: must be true or false, got {value!r} ({type(value).__name__})")
    return bool(value)


def choice(key: str, value, options: tuple[str, ...]) -> str:
    """A named option, one of `options`."""
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{key}: must be one of {', '.join(options)}; got {value!r}")
    return value


def slack_tolerance(value) -> float:
    """`filter.slack_tol`: the relative row tolerance of condition 4, in [0, MAX_SLACK_TOL]."""
    return number("filter.slack_tol", value, low=0.0, high=MAX_SLACK_TOL)


def deadline_option(value) -> float | None:
    """`filter.deadline`: None (no limit) or seconds > 0."""
    return None if value is None else number("filter.deadline", value, low=0.0, low_open=True)


def rows_met(G: np.ndarray, b: np.ndarray, u: np.ndarray, tol: float) -> bool:
    """Condition 4: every row of G u >= b holds up to tol times its own scale,
    G_i u - b_i >= -tol (|G_i| . |u| + |b_i|).

    Args:
        G: (r, m) constraint rows.
        b: (r,) right-hand sides.
        u: (m,) the input that is applied.
        tol: the relative tolerance (`filter.slack_tol`).

    Returns:
        Whether every row holds (a NaN anywhere fails).
    """
    if _jit.enabled() and G.ndim == 2 and G.dtype == np.float64 and b.dtype == np.float64:
        return kernels.rows_met(G, b, np.asarray(u, dtype=np.float64), float(tol))  # the same test, compiled
    lhs = G @ u
    lhs -= b
    if lhs.min(initial=np.inf) >= 0.0:  # every row met exactly (NaN is not >= 0: the full test fails it)
        return True
    scale = np.abs(G) @ np.abs(u)
    scale += np.abs(b)
    scale *= -tol
    return bool((lhs >= scale).all())


def barrier_violation(h_now: float, h_k0: float, h_min: float = math.inf) -> str:
    """Conditions 1-2.

    Args:
        h_now: the smallest true barrier at the measured state.
        h_k0: the smallest robust barrier of the present (k = 0).
        h_min: the smallest robust barrier over the predicted horizon.

    Returns:
        "" when all are >= 0, else the reason for the fallback (NaN fails).
    """
    if not (h_now >= 0 and h_k0 >= 0):
        return (
            f"the measured state violates a barrier (true h = {h_now:.3g}, robust h at k = 0 = "
            f"{h_k0:.3g}): it is already unsafe, nothing can be certified"
        )
    if not h_min >= 0:
        return f"backup trajectory not certified (robust barrier {h_min:.3g} < 0 within the horizon)"
    return ""


def bounded_nominal(u0: np.ndarray, lo: np.ndarray, hi: np.ndarray, reach: float) -> np.ndarray:
    """Nominal inputs far outside the input box moved towards it (module docstring).

    A point farther than `reach` (max-norm) outside the box, u0 = p + d with p = clip(u0), moves along its
    own direction to p + d reach / max|d|.

    Args:
        u0: (..., m) nominal inputs.
        lo: (m,) lower input bounds.
        hi: (m,) upper input bounds.
        reach: the distance kept (`nominal_reach`).

    Returns:
        (..., m) inputs; points within reach as they are (the same array when none moves).
    """
    p = np.minimum(np.maximum(u0, lo), hi)
    d = u0 - p
    s = np.abs(d).max(axis=-1, keepdims=True)
    far = s > reach
    if not far.any():
        return u0
    return np.where(far, p + d * (reach / np.where(far, s, 1.0)), u0)


def nominal_reach(lo: np.ndarray, hi: np.ndarray) -> float:
    """The reach of `bounded_nominal`: NOMINAL_REACH times the box's largest width (at least NOMINAL_REACH
    for a degenerate box).

    Args:
        lo: (m,) lower input bounds.
        hi: (m,) upper input bounds.

    Returns:
        The reach.
    """
    return NOMINAL_REACH * max(1.0, float(np.max(hi - lo)))
