# Backup (hover_pd) trajectories that actually reach the ground region (SPEC §3: the authors' data barely go
# below z = 0.3 m): low starts z0 in [0.05, 0.5], near-level attitude, descending v_z in [-2, 0] (the legacy
# lander's 2 m/s included), 1.5 s each (151 samples: with horizon=100 every start that stays airborne for
# 1 s is an anchor), cut at ground contact z <= 0.05 (backup.land_altitude; the contact sample is kept).
# Needs the ground-effect world: system=quadrotor_ground_effect backup=hover_pd dictionary=quadrotor51.
# Size: 1,000 trajectories collect in ~1 min on this 2-core CPU (the feasibility study of SPEC §1.4 used
# 4,000 of 2 s); raise n_trajectories for the bound's coverage.
for_system: quadrotor   # the system this box is written for (its name); a run with another refuses it
path: null
n_trajectories: 1000
n_samples: 151
Ts: 0.01
ts: 1.0e-3
#          x     y    z     phi                   theta                 psi                   vx    vy   vz
omega_lo: [-0.5, -0.5, 0.05, -0.2617993877991494, -0.2617993877991494, -0.2617993877991494, -0.5, -0.5, -2.0,
           -0.2617993877991494, -0.2617993877991494, -0.2617993877991494, 450.0, 450.0, 450.0, 450.0]
omega_hi: [0.5, 0.5, 0.5, 0.2617993877991494, 0.2617993877991494, 0.2617993877991494, 0.5, 0.5, 0.0,
           0.2617993877991494, 0.2617993877991494, 0.2617993877991494, 550.0, 550.0, 550.0, 550.0]
val_fraction: 0.2
