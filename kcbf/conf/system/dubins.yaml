# Dubins car, paper Sec. V.A (SPEC §2)
_target_: kcbf.systems.DubinsCar
v_max: 0.15   # m/s, speed saturation
a_max: 0.1    # m/s^2
r_max: 3.141592653589793  # rad/s
