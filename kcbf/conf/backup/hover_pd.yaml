# PD to hover (SPEC §3; kcbf/backup/quadrotor.py): e_v = (-0.7 vb_x, -0.7 vb_y, -v_z), vb = Rz(-psi) v, attitude
# PD 10 / 1, yaw-rate damping 2, feed-forward 7.58648 / (c_phi c_theta), voltages clamped to [0.5, 14.8].
_target_: kcbf.backup.HoverPD
hover_voltage: 7.58648
k_velocity_xy: 0.7
k_velocity_z: 1.0
k_attitude: 10.0
k_rate: 1.0
k_yaw_rate: 2.0
s0_radius: 0.1          # S0 = {||(v, phi, theta)|| <= s0_radius}: terminal barrier h^S = s0_radius^2 - ||.||^2
land_altitude: 0.05     # m: recorded trajectories end at ground contact z <= this (null: never)
