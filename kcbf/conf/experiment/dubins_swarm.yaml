# @package _global_
# Paper V.B: 5 Dubins robots on a 0.8 m circle swap through the centre and come back, alpha 1.1.
# More robots: scenario.n_agents=10 (radius: scenario.radius=...). Without checkpoint= eval.py first trains
# a controller with this same config into <run>/train (a few seconds).
defaults:
  - override /system: dubins
  - override /backup: brake_and_turn
  - override /scenario: swarm
  - override /filter: swarm
filter:
  alpha: 1.1
