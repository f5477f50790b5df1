# @package _global_
# Paper V.B with the fixed obstacle: 5 robots swap around the obstacle (-0.3, 0.1), r 0.2, alpha 1.25
defaults:
  - override /system: dubins
  - override /backup: brake_and_turn
  - override /scenario: swarm
  - override /filter: swarm
scenario:
  name: swarm_obstacle
  obstacles: [[-0.3, 0.1, 0.2]]
filter:
  alpha: 1.25
