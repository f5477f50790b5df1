# x1_dot = mu x1 + u1, x2_dot = lam (x2 - x1^2) + u2 (kcbf/systems/linear.py): smooth, with a known finite
# Koopman lift under linear feedback. A test system for learned lifts (no filter scenario).
_target_: kcbf.systems.SlowManifold
mu: 0.5          # open-loop rate of x1 (unstable); backup gain 1.5 makes it -1
lam: -3.0        # rate towards the slow manifold x2 = x1^2
u_max: 100.0     # input bound, never active on the data box
max_speed: 10.0  # bound on ||x_dot|| over the data box (for the filter's inter-sample margin)
