# @package _global_
# The landing (experiment=quadrotor_landing) with a PAC check of its sound bound (kcbf/bounds/pac_check.py) on
# two boxes, 13,809 states uniform on each, their true backups simulated:
#   0. the final descent: the hidden final-descent states' distribution (kcbf/pipeline/scenarios/landing.py,
#      final_descent_states: z in [0.042, 0.1] m, v_z in [-0.3, 0] m/s, within 3 cm of the pad, nearly level,
#      rotor speeds 0.85-1 x hover);
#   1. the descent corridor: the envelope of scenario 3's airborne states (98% of its agent-steps under
#      filter.certificate=sound lie in it) from 2.1 m down to the pad.
# The bound's worst-case terms are kept x max(the least scale that covers every sample of both, 1); the bound is
# pac (eps 1e-3, beta 1e-6, each box) inside either box, `estimated` elsewhere. The filter runs on the sound
# bound and reports the kind per agent and step (metrics.json: certificate_steps_<kind>). The two checks add
# 23 min to the training on a 2-core CPU with the true futures in torch; they are simulated in numpy since
# (6-8x faster in turns on a loaded CPU: docs/certificate.md).
defaults:
  - quadrotor_landing
  - _self_
bound:
  pac_check:
    boxes:
      - {0: [-0.03, 0.03], 1: [-0.03, 0.03], 2: [0.042, 0.1], 3: [-0.03, 0.03], 4: [-0.03, 0.03],
         5: [-0.03, 0.03], 6: [-0.05, 0.05], 7: [-0.05, 0.05], 8: [-0.3, 0.0], 9: [-0.05, 0.05],
         10: [-0.05, 0.05], 11: [-0.05, 0.05],        # rotor speeds: 0.85-1 x the hover speed 497.61 rad/s
         12: [422.970379, 497.612211], 13: [422.970379, 497.612211], 14: [422.970379, 497.612211],
         15: [422.970379, 497.612211]}
      - {0: [-0.15, 0.15], 1: [-0.15, 0.15], 2: [0.042, 2.1], 3: [-0.14, 0.14], 4: [-0.14, 0.14],
         5: [-0.025, 0.025], 6: [-0.22, 0.22], 7: [-0.22, 0.22], 8: [-1.15, 0.06], 9: [-2.4, 2.4],
         10: [-2.4, 2.4], 11: [-0.06, 0.06], 12: [300.0, 660.0], 13: [300.0, 660.0], 14: [300.0, 660.0],
         15: [300.0, 660.0]}
    eps: 1.0e-3
    beta: 1.0e-6
filter:
  certificate: sound
