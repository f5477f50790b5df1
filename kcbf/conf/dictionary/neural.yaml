# Learned lift phi(x) = [1, x, N(s(x))]: an MLP on a fixed input normalisation (the training data's box),
# trained with the differentiable EDMD head (conf/trainer). C_x stays an exact selector.
_target_: kcbf.dictionaries.factories.neural
width: 32             # hidden units per layer (>= 1)
depth: 2              # hidden layers (>= 1)
features: 24          # learned features appended to [1, x] (D = 1 + n + features)
activation: tanh      # tanh | softplus: 1-Lipschitz, so L is certified by the product of spectral norms
input_coords: auto    # coordinates the MLP sees; auto: those the backup flow is not invariant to under
                      # bound.symmetry (Dubins, se2: v and theta; X, Y enter through the state block), or a list
angle_coords: auto    # fed as (cos, sin); auto: the system's periodic coordinates and an SE(2) heading, or a list
