# @package _global_
# Learn from the authors' recorded Dubins trajectories instead of simulating new ones
defaults:
  - override /data: reference
  - override /scenario: obstacle_sim
filter:
  alpha: 2.0
