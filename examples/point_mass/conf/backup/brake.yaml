_target_: point_mass.Brake
v_scale: 0.1   # m/s: full braking above, linear below
