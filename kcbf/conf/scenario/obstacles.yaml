# One robot from a start to a goal past disc obstacles, its legacy controller supervised by the robust filter
# (kcbf/pipeline/scenarios/obstacles.py). Any system with position coordinates: give the start (n values),
# the goal (2), the obstacles [[cx, cy, r], ...], the duration and the legacy controller, e.g.
#   scenario=obstacles scenario.legacy._target_=mymod.MyLegacy scenario.start=[...] scenario.goal=[gx,gy]
_target_: kcbf.pipeline.scenarios.ObstacleCourse
name: obstacles
for_system: null        # any system
start: ???
goal: ???
obstacles: []
duration: ???           # s (the control period is the checkpoint's Ts)
goal_tolerance: 0.05    # m: the goal counts as reached closer than this (at a control instant)
return_to_start: false  # the task also comes back to the start
legacy:
  _target_: ???         # built as Legacy(goal=[gx, gy], **options), called legacy(t, x) -> u (kcbf/legacy)
