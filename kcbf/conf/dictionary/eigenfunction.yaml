# Eigenfunctions of the linearised backup loop composed with a learned diffeomorphism (Folkestad et al., the
# paper's ref. [15]; kcbf/dictionaries/eigenfunction.py). Needs a C^1 backup loop with a hyperbolic
# equilibrium: e.g. experiment=slow_manifold. With system=dubins it refuses (brake-and-turn is not smooth at v = 0).
_target_: kcbf.dictionaries.factories.eigenfunction
degree: 2             # products of principal eigenfunctions up to this total degree
width: 32             # the diffeomorphism's MLP
depth: 2
activation: tanh
