# @package _global_
# The point mass through an obstacle course: train the Koopman model of its braking backup, then filter its
# go-to-goal controller (python train.py --config-dir conf experiment=point_mass; the same for eval.py)
defaults:
  - override /system: point_mass
  - override /backup: brake
  - override /dictionary: monomial
  - override /scenario: obstacles
data:
  for_system: point_mass
  omega_lo: [-1.5, -1.0, -0.5, -0.5]
  omega_hi: [1.5, 1.0, 0.5, 0.5]
  n_trajectories: 400
scenario:
  name: point_mass_course
  start: [-1.0, 0.0, 0.0, 0.0]
  goal: [1.0, 0.0]
  obstacles: [[0.0, 0.03, 0.15]]
  duration: 12.0
  legacy:
    _target_: point_mass.GoToGoal
filter:
  alpha: 1.0
