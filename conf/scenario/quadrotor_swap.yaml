# The authors' timing experiment (paper V.C, Table I): two quadrotors at 1 m swap places, head on, each
# supervised by its own robust CBF-QP with the pairwise barrier only (scenario.variant=1). Use with
# experiment=quadrotor_landing scenario=quadrotor_swap (the landing controller's model and margins).
name: quadrotor_swap
type: landing
variant: 1
starts: [[-0.6, 0.02, 1.0], [0.6, -0.02, 1.0]]
dt: 0.005
duration: 6.0
land_altitude: 0.05
d_min: 0.15
ground: {z0: 0.04, curvature: 5.0}
nominal_substeps: 1
legacy:
  target_position: [[0.6, -0.02, 1.0], [-0.6, 0.02, 1.0]]   # each goes to the other's start
  target_velocity: [0.0, 0.0, 0.0]
