"""Legacy (nominal) controllers of systems whose scenarios are still being built (Dubins: kcbf/sim/legacy.py).

`LandingPD` (quadrotor, paper V.C) lives here, not in kcbf/sim/, while kcbf/sim/ is being reworked; it has the
same call interface as `kcbf.sim.legacy.GoToGoalAndReturn`: ``u0 = controller(x (n,), t) -> (m,)`` in numpy.
"""

from kcbf.controllers.quadrotor import LandingPD

__all__ = ["LandingPD"]
