# 16-state quadrotor with motor dynamics, paper Sec. V.C (SPEC §3; kcbf/systems/quadrotor.py).
# f, g are the nominal model; ground_effect / thrust_noise only change the world simulator (step), which is
# what data collection and closed-loop simulation use. With ground effect on, see system=quadrotor_ground_effect.
_target_: kcbf.systems.Quadrotor
mass: 2.424                 # kg
gravity: 9.80665            # m/s^2
inertia: [0.026644, 0.029230, 0.046516]  # kg m^2, body diagonal
prop_diagonal: 0.6          # m, prop-to-prop diagonal D (arm offset D / (2 sqrt 2))
k_f: 2.4e-5                 # N / (rad/s)^2
k_t: 4.5e-7                 # N m / (rad/s)^2
K_v: 73.52941176470588      # (rad/s) / V = 1 / 0.0136
motor_resistance: 0.1       # Ohm
J_rot: 3.5e-5               # kg m^2
J_prop: 3.5e-5              # kg m^2
voltage_min: 0.5            # V
voltage_max: 14.8           # V
ground_effect: false        # unmodelled thrust amplification gamma(z) in the world simulator
rotor_radius: 0.1           # m, r of gamma(z)
ground_effect_side: 0.424264  # m, dd of gamma(z)
ground_effect_min_z: 0.04   # m, gamma(z) is evaluated at max(z, this) (its pole is at r/4 = 0.025 m)
thrust_noise: 0.0           # m/s^2 std of a random acceleration along b3, times max(0, 1 - z); authors: 0.05
noise_hold: 0.01            # s, the noise is redrawn every noise_hold (piecewise constant)
noise_seed: 0
max_speed: 3.0              # m/s, assumed bound on ||v|| for the inter-sample margin (not enforced)
integration_step: 1.0e-3    # s, Richardson-extrapolated RK4 substep of the world simulator
# bound.symmetry=auto is the quadrotor's position_xy (x, y carried by translation); horizon=100 is the
# paper's 1 s backup horizon.
