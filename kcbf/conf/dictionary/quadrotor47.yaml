# The paper's 47 quadrotor functions (SPEC §3; kcbf/dictionaries/quadrotor.py): [1, x, T(eta) omega terms,
# b3 W_i, W_i, gyroscopic products, yaw-frame velocity terms, 1/(c_phi c_theta)]. The quadrotor's own lift.
_target_: kcbf.dictionaries.factories.handcrafted
variant: 47
