# Learned lift phi(x) = [1, x, f(x)], f = vec((r(x) N(s(x))) x [1, cos, sin of the modulated angles]): an
# MLP N on a fixed input normalisation (the training data's box), optionally gated to vanish on the backup's
# rest set, modulated by the heading; trained with the differentiable EDMD head (conf/trainer). C_x stays an
# exact selector.
_target_: kcbf.dictionaries.factories.neural
width: 32             # hidden units per layer (>= 1)
depth: 2              # hidden layers (>= 1)
features: 8           # MLP outputs F; D = 1 + n + F (1 + 2 |modulate_coords|) (Dubins: 1 + 4 + 8 x 3 = 29)
activation: tanh      # tanh | softplus: slope in [0, 1], so L is certified (LipSDP, products, bisection)
input_coords: auto    # coordinates the MLP sees; auto: those the backup flow is not invariant to under
                      # bound.symmetry (Dubins, se2: v; X, Y enter through the state block, theta through the
                      # modulation), or a list
angle_coords: auto    # fed as (cos, sin); auto: the system's periodic coordinates among the inputs, or a list
rest_coords: null     # gate r(x) = G (x_R - x*_R) / h_R: every learned feature vanishes where the backup
                      # comes to rest; auto: the coordinates in which the data's trajectories end at one
                      # value (Dubins: v; hover: tilt, velocities, rates, rotor speeds; none when every
                      # coordinate settles, an isolated equilibrium); null (default): no gate; or a list.
                      # Opt-in: where the data end before the flow settles (the slow manifold: x2 only)
                      # auto gates the wrong set
rest_tolerance: 0.1   # auto: spread of the last states below this share of the coordinate's range
modulate_coords: auto # angles whose (cos, sin) multiply the features; auto: the bound's SE(2) heading
                      # (Dubins: theta); null: none; or a list
