# Paper V.C, Fig. 2: three quadrotors start hovering and land on one pad at the origin under the legacy PD
# lander (kcbf/legacy/quadrotor.py, 2 m/s descent on purpose), supervised by decentralised robust CBF-QPs
# (filter=landing, kcbf/safety/landing.py). A quadrotor has landed at z <= land_altitude; it is then switched
# off and taken off the pad (kcbf/sim/landing.py says why they land one after the other).
_target_: kcbf.pipeline.scenarios.Landing
name: landing
for_system: quadrotor
variant: all           # 1: collision barrier only; 2: + ground barrier, nominal-model flow; 3: + ground barrier,
                       # Koopman model learned with ground effect; all: the three in one run (Fig. 2)
starts: [[0.1299, -0.075, 1.0], [0.0, 0.15, 1.5], [-0.1299, -0.075, 2.0]]
dt: 0.005              # s, control period (input held)
duration: 12.0         # s, upper limit: the episode ends when every quadrotor has landed
land_altitude: 0.05    # m
d_min: 0.15            # m, collision barrier ||p_i - p_j||^2 - d_min^2
ground: {z0: 0.04, curvature: 5.0}   # ground barrier z - z0 - curvature (x^2 + y^2) (variants 2 and 3)
nominal_substeps: 1    # RK4 steps per Ts of the nominal-model flow (variant 2)
descent_states: 600    # hidden final-descent states on which train.py reports both certificates
legacy:                # the lander of all quadrotors (LandingPD options: gains, target_velocity, ...)
  _target_: kcbf.legacy.LandingPD
