# The authors' ground-effect quadrotor data (uav_ge_train_data.mat, simulated with ground effect and thrust
# noise; their 51-function model was fitted on it): 250 trajectories of 56..101 samples (Ts = 0.01 s), z0 in
# [0.5, 2], min z 0.27 m, each cut once ||(v, omega)|| < 0.05. Use horizon <= 99 (e.g. horizon=50).
for_system: quadrotor   # the system this box is written for (its name); a run with another refuses it
path: ${kcbf_data:koopman-cbf/uav_ge_train_data.mat}  # shipped in kcbf/reference_data (MIT, see its LICENSE)
n_trajectories: 250
n_samples: 100
Ts: 0.01
ts: 1.0e-3
omega_lo: [-1.0, -1.0, 0.5, -0.5235987755982988, -0.5235987755982988, -0.2617993877991494, -1.0, -1.0, -1.0,
           -0.2617993877991494, -0.2617993877991494, -0.2617993877991494, 450.0, 450.0, 450.0, 450.0]
omega_hi: [1.0, 1.0, 2.0, 0.5235987755982988, 0.5235987755982988, 0.2617993877991494, 1.0, 1.0, 1.0,
           0.2617993877991494, 0.2617993877991494, 0.2617993877991494, 550.0, 550.0, 550.0, 550.0]
val_fraction: 0.2
