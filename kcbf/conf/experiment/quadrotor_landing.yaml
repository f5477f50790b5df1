# @package _global_
# Paper V.C, Fig. 2: three quadrotors land on one pad (SPEC §3). train.py fits the 47-function Koopman model
# on ground-effect data with its sound bound and calibrated conformal margins (the 51 functions' least
# squares is unstable on these data, rho(A) = 8.3, and worse than the 47 once its spectrum is capped:
# dictionary=quadrotor51 edmd.spectral_cap=1.0 edmd.max_spectral_radius=null to try); eval.py runs scenario.variant
# 1, 2, 3 (default: all) and writes metrics.json, rollout_<v>.npz and landing.png. Without checkpoint= eval.py
# trains first into <run>/train.
defaults:
  - override /system: quadrotor_ground_effect
  - override /backup: hover_pd
  - override /data: quadrotor_landing
  - override /dictionary: quadrotor47_gated
  - override /scenario: landing
  - override /filter: landing
horizon: 100           # K: 100 steps of Ts = 0.01 s (1 s)
predict_frame: yaw     # predict from the canonical state (p_xy = 0, psi = 0; kcbf/koopman/frame.py) | world
backup:
  land_altitude: 0.041 # record the backup down to the ground barrier's base (the critical final centimetre)
trainer:                 # learned lifts (dictionary=neural) on these 16-state, 100-step windows
  epochs: 60             # ~2 min on 2 CPU cores (data.path=uav_ge_train_data.mat, 200 trajectories)
  window_starts: 16      # 16 random window starts per trajectory and step (of ~100): ~6x cheaper steps
edmd:
  ridge: 1.0e-6
  max_spectral_radius: 1.01  # refuse an unstable fit (the 51 functions: rho = 8.3 on these data)
bound:
  symmetry: position_xy  # output p; x, y carried by translation; z is not (ground effect); what auto gives
  prop2: false           # no Proposition-2 diagnostic (it would keep every data state in the checkpoint)
  max_anchors: 10000    # ~24 MB of recorded futures in the checkpoint
  groups: {xy: [0, 1], z: [2]}   # separate bounds for x, y and for z
  gains: estimated       # kept as pinned (tests/test_regression_paper.py): 256 sampled sensitivities x 1.5;
                         # auto would give pac. The landing filter runs filter.certificate=statistical anyway
  first_order:           # true sensitivities at these anchors: first-order flow term (kcbf/bounds/build.py)
    anchors: 1500        # ~25 MB (float32, 101 x 3 x 14 per anchor)
    region: {2: [0.0, 0.25], 8: [-0.8, 0.3]}   # picked here first: the final descent
    inflate: 1.5         # on the estimated remainder constant
    pairs: 4             # nearest picked anchors per anchor in the remainder estimate
filter:
  ground_alpha: 150.0        # ground rows: at 2 the quadrotor hovers at 0.11 m (the rows cap how far the voltage may
                             # drop below the backup's, which climbs in the ground effect); 50: 0.051 m; 150 lands
  pair_alpha: 2.0            # pairwise rows: at 150 the agents close in fast, then jumps of the radii lose the pair
  torque_weight: 10.0        # QP cost collective^2 + 10 (roll^2 + pitch^2 + yaw^2) in voltage patterns: at 1 the QP
                             # passes the lander's saturated torques through and tilts the quadrotor off the data
  certificate: statistical   # sound | statistical (conformal margins) | none
  buffer: 0.01               # m, extra radius in the QP rows only (kcbf/safety/landing.py)
  drift: end                 # drift term of the CBF condition: at k = K only (end) | every k (flow) | shift | none (eq. 15)
margin:                  # split-conformal margins (kcbf/bounds/conformal.py): statistical, not certified
  norm_quantile: 0.99    # normaliser: this quantile of the k-step errors (per region, group, k)
  local_k: 8             # knn: margins scale with the errors at the 8 nearest calibration starts
  local_floor: 0.05
  local_model: ridge     # knn (mean score of the local_k nearest starts) | ridge (smooth: log-score ridge fit)
  local_coords: [2, 6, 7, 8]   # ridge: z and the velocity (they change slowly, so do the margins)
  local_ridge: 0.01
  support_pad: 0.0       # +inf margins outside the box of the calibration starts (null: no such check)
  level: 0.95            # joint coverage over k = 0..K and the groups, per region
  calibration_scale: 1.0 # calibration trajectories per box, as a share of data.n_trajectories (fresh seed);
                         # a finite q needs >= level / (1 - level) quantile windows per region (19 at 0.95,
                         # 999 at 0.999): level 0.999 needs calibration_scale 6 (the smallest region gets ~0.1
                         # window per trajectory) and data.collector.n_runs 2400 (near-ground starts are capped
                         # at the descents' pool), else that region's margins are +inf (logged)
  preselect: false       # true: one window per trajectory and region drawn before any window is built (memory:
                         # 12,000 trajectories' windows at K = 100 are 8 GB); false: as pinned
  closed_loop:           # calibration like the filtered closed loop (kcbf/pipeline/coverage.py): after the first
    episodes: 0          # calibration run this many filtered episodes (0: off), randomised hover starts,
    states_per_episode: 400  # draw this many visited agent-steps per episode, simulate the true backup from each
    variant: 3           # the scenario variant run
    start_xy: 0.05       # m, hover starts moved by a disc of this radius
    start_z: 0.2         # m, and by U[-start_z, start_z] in altitude
    one_per_episode: false  # true: one window per episode and region (exactly exchangeable, few windows)
    replace: false       # true: calibrate on the closed-loop windows only; false: add them to the on-policy ones
    certified_only: false  # true: draw the states only from steps where the filter certified an input (no
                           # fallback), where the margins decide (at 99.9% nearly every miss was at one)
    passes: 1            # repeat with new episodes under the last pass's margins (each pass its own starts)
    seed_offset: 104729  # the episodes' seed: seed + seed_offset (+ 7 per pass)
  groups:                # xy: horizontal error ball; z_below / z_above: how far the true z lies below / above
    xy: [0, 1]
    z_below: {components: [2], side: below}
    z_above: {components: [2], side: above}
  regions:               # first match wins; boxes on state coordinates {index: [lo, hi]}
    - {name: pad, box: {2: [0.0, 0.12], 8: [-0.35, 0.1]}}
    - {name: fast_near_ground, box: {2: [0.0, 0.4], 8: [-5.0, -0.35]}}
    - {name: final_descent, box: {2: [0.0, 0.25], 8: [-0.8, 0.3]}}
    - {name: approach, box: {}}
mc:
  start_noise: {position: 0.02, heading: 0.0}   # montecarlo.py: hover starts moved in x, y (no heading)
