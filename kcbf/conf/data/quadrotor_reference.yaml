# The authors' newest quadrotor data without ground effect (uav_train_data.mat): 250 trajectories of 48..100
# samples (Ts = 0.01 s), z0 in [0.2, 2], each cut when z <= 0.05 or once ||(v, omega)|| < 0.05.
# No trajectory has more than 100 samples: use horizon <= 99 (e.g. horizon=50) so anchors exist.
for_system: quadrotor   # the system this box is written for (its name); a run with another refuses it
path: ${kcbf_data:koopman-cbf/uav_train_data.mat}  # shipped in kcbf/reference_data (MIT, see its LICENSE)
n_trajectories: 250
n_samples: 100
Ts: 0.01
ts: 1.0e-3
omega_lo: [-1.0, -1.0, 0.2, -0.5235987755982988, -0.5235987755982988, -0.2617993877991494, -1.0, -1.0, -1.0,
           -0.2617993877991494, -0.2617993877991494, -0.2617993877991494, 450.0, 450.0, 450.0, 450.0]
omega_hi: [1.0, 1.0, 2.0, 0.5235987755982988, 0.5235987755982988, 0.2617993877991494, 1.0, 1.0, 1.0,
           0.2617993877991494, 0.2617993877991494, 0.2617993877991494, 550.0, 550.0, 550.0, 550.0]
val_fraction: 0.2
