"""Legacy (nominal) controllers: the controllers a safety filter supervises (task side).

The protocol a scenario relies on (a user's controller, named by ``scenario.legacy._target_``, too):

- built as ``Legacy(goal=[gx, gy], **kwargs)`` from its config node; a constructor that also names
  ``system``, ``start`` or ``return_to_start`` among its parameters receives those from the scenario (the
  world's system object, the start state (n,), the scenario's flag);
- called ``legacy(t, x) -> u``: time t (s) and the state x, a float64 numpy array (n,), give the input
  u (m,); a controller of several agents at once (`LandingPD`) takes (N, n) and gives (N, m);
- a controller written for one system refuses another at construction, naming the key.
"""

from kcbf.legacy.dubins import GoToGoalAndReturn
from kcbf.legacy.quadrotor import LandingPD

__all__ = ["GoToGoalAndReturn", "LandingPD"]
