# The authors' own Dubins data (200 trajectories from v = v_max, 16 samples each)
for_system: dubins   # the system this box is written for (its name); a run with another refuses it
path: ${kcbf_data:koopman-cbf/dubin_train_data.mat}  # shipped in kcbf/reference_data (MIT, see its LICENSE)
n_trajectories: 200
n_samples: 16
Ts: 0.1
ts: 0.02
omega_lo: [-1.6, -1.0, 0.15, 0.0]
omega_hi: [1.6, 1.0, 0.15, 6.283185307179586]
val_fraction: 0.2
