# @package _global_
# Paper V.A, Robotarium setup: obstacle (0, 0) r 0.2, alpha 1.1, start/goal on the 0.8 m circle
defaults:
  - override /system: dubins
  - override /backup: brake_and_turn
  - override /scenario: robotarium
filter:
  alpha: 1.1
