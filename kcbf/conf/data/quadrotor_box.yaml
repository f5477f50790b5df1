# Backup (hover_pd) trajectories from the authors' box Omega (SPEC §3): 250 trajectories, inner step 1e-3 s,
# Ts = 0.01 s, 1 s (101 samples, or fewer when one reaches the ground, z <= 0.05: backup.land_altitude).
# The authors also cut a trajectory once ||(v, omega)|| < 0.05 (checked every inner step); we record the full
# second so that every start has its K = 100 step future for the bound.
# Use with system=quadrotor backup=hover_pd horizon=100 (the test of conf/ pairs them via `system` below).
for_system: quadrotor   # the system this box is written for (its name); a run with another refuses it
path: null
n_trajectories: 250
n_samples: 101
Ts: 0.01
ts: 1.0e-3
#          x     y    z    phi       theta     psi       vx  vy  vz  omega (3)                          Omega (4)
omega_lo: [-1.0, -1.0, 0.2, -0.5235987755982988, -0.5235987755982988, -0.2617993877991494, -1.0, -1.0, -1.0,
           -0.2617993877991494, -0.2617993877991494, -0.2617993877991494, 450.0, 450.0, 450.0, 450.0]
omega_hi: [1.0, 1.0, 2.0, 0.5235987755982988, 0.5235987755982988, 0.2617993877991494, 1.0, 1.0, 1.0,
           0.2617993877991494, 0.2617993877991494, 0.2617993877991494, 550.0, 550.0, 550.0, 550.0]
val_fraction: 0.2
