# The 47 quadrotor functions plus the ground-effect terms W_i / (1 - (r/(4z))^2), i = 1..4 (51; landing
# scenario 3). The quadrotor's own lift.
_target_: kcbf.dictionaries.factories.handcrafted
variant: 51
