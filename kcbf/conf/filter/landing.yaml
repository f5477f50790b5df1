# Decentralised robust CBF-QPs of landing quadrotors: ground and pair barriers (paper V.C; kcbf/safety/landing.py)
_target_: kcbf.safety.landing.LandingCBFFilter
ground_alpha: 1.0     # class-K gain of the ground rows
pair_alpha: null      # class-K gain of the pair rows (null: ground_alpha)
certificate: sound    # sound (error bound) | statistical (conformal margins, if trained) | none
buffer: 0.01          # m, extra radius in the QP rows only
drift: end            # drift term of the CBF condition: at k = K only (end) | every k (flow) | shift | none (eq. 15)
torque_weight: 1.0    # QP cost collective^2 + w (roll^2 + pitch^2 + yaw^2) in the backup's input patterns
pair_margin: auto     # auto: max_speed Ts / 2
ground_margin: auto   # auto: a_max Ts^2 / 8
slack_cost: 1.0e6
slack_tol: 1.0e-6
backend: daqp         # daqp | active_set (the same exact path, hand-written) | clarabel | cvxpy
deadline: null
drop_redundant: true
require: null        # least certificate kind accepted: certified | pac | statistical | estimated (null: any);
                     # unmet, the backup at every step (kcbf/bounds/kinds.py)
adaptive:            # online recalibration of statistical margins (adaptive conformal, kcbf/safety/adaptive.py)
  enabled: false     # off: the margins stay as calibrated
  gamma: 0.0005      # ACI step: alpha_t += gamma (alpha - miss) after each checked window (Gibbs & Candes use
                     # 0.005; the landing's feedback comes one horizon late and 0.005 drove alpha_t to -1.1)
  alpha: null        # target miscoverage (null: 1 - margin.level)
  source: backup     # backup: windows where the backup was applied (what a robot sees) | simulator: the world's
                     # true backup flow from every visited state, used once the window has elapsed (a twin)
  every: 1           # simulator: check a window every this many calls
  batch: 64          # simulator: windows simulated at once
