# The paper's 47 quadrotor functions (SPEC §3; kcbf/dictionaries/quadrotor.py): [1, x, T(eta) omega terms,
# b3 W_i, W_i, gyroscopic products, yaw-frame velocity terms, 1/(c_phi c_theta)]. Needs system=quadrotor.
name: handcrafted
variant: 47
