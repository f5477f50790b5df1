# @package _global_
# Paper V.A, the authors' simulation: obstacle (0.5, 0) r 0.05, alpha 2, 10 s at 10 Hz
defaults:
  - override /system: dubins
  - override /backup: brake_and_turn
  - override /scenario: obstacle_sim
filter:
  alpha: 2.0
