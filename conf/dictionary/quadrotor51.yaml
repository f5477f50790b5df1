# The 47 quadrotor functions plus the ground-effect terms W_i / (1 - (r/(4z))^2), i = 1..4 (51; landing
# scenario 3). Needs system=quadrotor (or quadrotor_ground_effect).
name: handcrafted
variant: 51
