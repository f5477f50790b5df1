# @package _global_
# Learned eigenfunctions on a smooth system with a hyperbolic equilibrium (no filter scenario: train only).
# Closed loop x1_dot = -x1, x2_dot = -3 (x2 - x1^2): eigenvalues -1, -3, -2 (with x1^2), a finite lift.
defaults:
  - override /system: slow_manifold
  - override /backup: linear_feedback
  - override /data: slow_manifold_box
  - override /dictionary: eigenfunction
backup:
  gain: [[1.5, 0.0], [0.0, 0.0]]
trainer:               # the schedule its documented results were measured with
  epochs: 150
  patience: 25
bound:
  symmetry: none
