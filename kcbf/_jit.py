"""Just-in-time compiled kernels for the per-step paths (numba), with the numpy paths as the fallback.

One state through numpy costs a few microseconds per call however little it computes (a ufunc call is
~1-4 us on a small array), so a step of a few dozen calls is dominated by call overhead. The kernels in
kcbf (`kcbf.dictionaries.polytrig`, `kcbf.bounds.error_bound`, `kcbf.safety.filter`, the quadrotor's world
step `kcbf.systems.quadrotor_kernels`) do the same arithmetic
in one compiled call. They are used when numba is importable and ``KCBF_JIT`` is not "0"; otherwise, or
when compiling fails, the numpy paths answer (the same values to rounding; tests compare the two).

Kernels are compiled on their first call and cached on disk (numba's ``cache=True``: next to the module,
or in numba's user-wide cache folder when the package folder is read-only), so the first call in a fresh
environment takes a second or two and later processes load them in milliseconds.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

try:  # numba is a dependency; a platform without a wheel for it runs the numpy paths
    import numba
except ImportError:  # pragma: no cover - numba is installed with kcbf
    numba = None

ENABLED = numba is not None and os.environ.get("KCBF_JIT", "1") != "0"


def njit(fn):
    """numba.njit(cache=True, nogil=True) when numba is enabled, else `fn` itself (the kernels are plain
    Python then: correct, slow, and only called by tests)."""
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


def enabled() -> bool:
    """Whether the per-step paths call the compiled kernels (numba importable, ``KCBF_JIT`` not "0")."""
    return ENABLED


def disable(reason: str) -> None:
    """Turn the kernels off for this process (a kernel failed to compile), saying why once."""
    global ENABLED
    if ENABLED:
        log.warning("compiled kernels disabled, the numpy paths answer instead: %s", reason)
    ENABLED = False
