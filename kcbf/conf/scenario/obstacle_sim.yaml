# Authors' simulation (V.A): straight to a point and back, obstacle in the way
defaults:
  - obstacles
  - _self_
name: obstacle_sim
for_system: dubins
start: [0.0, 0.0, 0.15, 0.0]
goal: [1.0, 0.0]
obstacles: [[0.5, 0.0, 0.05]]
duration: 10.0
return_to_start: true
legacy:
  _target_: kcbf.legacy.GoToGoalAndReturn
