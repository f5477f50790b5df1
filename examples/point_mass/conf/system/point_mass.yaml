_target_: point_mass.PointMass
a_max: 1.0   # m/s^2 per axis
v_max: 0.5   # m/s per axis (the data box and the certified region)
