# @package _global_
# The landing (experiment=quadrotor_landing) with a PAC check of its sound bound on the final descent
# (kcbf/bounds/pac_check.py): 13,809 states uniform on the box below, the hidden final-descent states'
# distribution (kcbf/pipeline/scenarios/landing.py, final_descent_states: z in [0.042, 0.1] m, v_z in [-0.3, 0]
# m/s, within 3 cm of the pad, nearly level, rotor speeds 0.85-1 x hover), their true backups simulated; the
# bound's worst-case terms are kept x max(the least scale that covers them all, 1), and the bound is pac
# (eps 1e-3, beta 1e-6) there, `estimated` elsewhere. The filter runs on the sound bound and reports the kind
# per agent and step. ~4 min more training on 2 cores.
defaults:
  - quadrotor_landing
  - _self_
bound:
  pac_check:
    box:                 # the rotor speeds: 0.85-1 x the hover speed 497.61 rad/s of the default quadrotor
      0: [-0.03, 0.03]
      1: [-0.03, 0.03]
      2: [0.042, 0.1]
      3: [-0.03, 0.03]
      4: [-0.03, 0.03]
      5: [-0.03, 0.03]
      6: [-0.05, 0.05]
      7: [-0.05, 0.05]
      8: [-0.3, 0.0]
      9: [-0.05, 0.05]
      10: [-0.05, 0.05]
      11: [-0.05, 0.05]
      12: [422.970379, 497.612211]
      13: [422.970379, 497.612211]
      14: [422.970379, 497.612211]
      15: [422.970379, 497.612211]
    eps: 1.0e-3
    beta: 1.0e-6
filter:
  certificate: sound
