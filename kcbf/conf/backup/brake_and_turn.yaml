# pi(x) = [-a_max sign(v), |v| r_max / v_max]; S0 = {v = 0}
_target_: kcbf.backup.BrakeAndTurn
stop_tolerance: null  # null: ts * a_max / 2 (the authors' rule)
s0_speed: 0.01        # terminal barrier h^S = s0_speed^2 - v^2
