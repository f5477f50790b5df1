# The authors' timing experiment (paper V.C, Table I): two quadrotors at 1 m swap places, head on, each
# supervised by its own robust CBF-QP with the pairwise barrier only (variant 1). Use with
# experiment=quadrotor_landing scenario=quadrotor_swap (the landing controller's model and margins).
defaults:
  - landing
  - _self_
name: quadrotor_swap
variant: 1
starts: [[-0.6, 0.02, 1.0], [0.6, -0.02, 1.0]]
duration: 6.0
legacy:
  _target_: kcbf.legacy.LandingPD
  target_position: [[0.6, -0.02, 1.0], [-0.6, 0.02, 1.0]]   # each goes to the other's start
  target_velocity: [0.0, 0.0, 0.0]
