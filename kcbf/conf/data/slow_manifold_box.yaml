# Backup trajectories of the slow-manifold system from the box [-1, 1]^2
for_system: slow_manifold   # the system this box is written for (its name); a run with another refuses it
path: null
n_trajectories: 200
n_samples: 33
Ts: 0.1
ts: 0.02
omega_lo: [-1.0, -1.0]
omega_hi: [1.0, 1.0]
val_fraction: 0.2
