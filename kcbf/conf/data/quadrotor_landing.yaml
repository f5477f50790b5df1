# Backup (hover_pd) trajectories for the landing experiment, with ground effect, started where landing
# quadrotors actually go (kcbf/data/landing.py): states recorded along n_runs simulated descents under blends
# of the legacy lander and the backup, half of them below near_ground_z, slightly jittered; from each, the
# backup for 1.5 s (ending at backup.land_altitude, 0.041 m in the experiment). A box of independent
# coordinates (conf/data/quadrotor_ground.yaml) spends most samples on states no lander visits.
for_system: quadrotor   # the system this box is written for (its name); a run with another refuses it
path: null
collector:             # on-policy starts (kcbf.data.landing.collect_landing_data), instead of a box
  _target_: kcbf.data.landing.collect_landing_data
  n_runs: 400            # simulated descents the starts are drawn from
  near_ground_share: 0.5 # share of starts below near_ground_z (m)
  near_ground_z: 0.25
  jitter: 0.02           # uniform perturbation of the starts, relative to the range of each coordinate
  descent:               # kcbf.data.landing.simulate_descents
    xy: 0.3              # m, starts hover at x, y in [-xy, xy]
    z_range: [0.15, 2.2] # m
    descent_speed: [0.1, 2.5]  # m/s, the legacy lander's target descent speed per run
    blend: [0.0, 1.0]    # u = lam u_legacy + (1 - lam) pi(x), lam per run
    run_time: 3.0        # s
    record_every: 0.05   # s
    floor: 0.045         # m, a run ends below this altitude
    input_noise: 4.0     # V: per run a ~ U[0, input_noise]; each rotor's voltage + U[-a, a], new every noise_hold
    noise_hold: 0.03     # s   (the filter's voltages leave the lander's; kcbf/data/landing.py)
n_trajectories: 2000
n_samples: 151         # 1.5 s: every start that stays airborne for 1 s is an anchor (horizon 100)
Ts: 0.01
ts: 1.0e-3
val_fraction: 0.0
