# Backup trajectories from Omega covering the operating region v in [0, v_max]
for_system: dubins   # the system this box is written for (its name); a run with another refuses it
path: null            # set to a .mat (reference layout) or .npz file to learn from recorded trajectories
n_trajectories: 400
n_samples: 33         # samples per trajectory (>= horizon + 1: every anchor needs a recorded K-step future)
Ts: 0.1               # Koopman step
ts: 0.02              # zero-order-hold inner step
omega_lo: [-1.6, -1.0, 0.0, 0.0]
omega_hi: [1.6, 1.0, 0.15, 6.283185307179586]
val_fraction: 0.2     # trajectories held out for the coverage / accuracy check
