# Robotarium run (V.A): obstacle at the centre, start and goal on the 0.8 m circle
defaults:
  - obstacles
  - _self_
name: robotarium
for_system: dubins
start: [-0.8, 0.0, 0.0, 0.0]
goal: [0.8, 0.0]
obstacles: [[0.0, 0.0, 0.2]]
duration: 30.0
return_to_start: true
legacy:
  _target_: kcbf.legacy.GoToGoalAndReturn
