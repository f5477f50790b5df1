# Regularised least squares (eq. 13a)
ridge: 1.0e-9         # Tikhonov weight in unit-RMS feature scaling
increment: true       # fit Z' - Z (the authors' form)
fix_constant: true    # keep the constant feature's row at e_1
max_spectral_radius: null  # refuse to export when rho(A') (A without the constant's 1) exceeds this
spectral_cap: null  # shrink eigenvalues with |lambda| > cap onto |lambda| = cap (stabilises an unstable fit; recorded in the checkpoint)
max_scaled_norm: 100.0  # ||S^-1 A S||_2 (S: the features' RMS; the raw ||A|| mixes their units) above
                        # this: refit with the ridge x10 per try (logged), up to max_ridge; refuse beyond.
                        # Dubins ~10, the landing's 47 functions 40, the authors' 51 on their data 366
                        # (ridge 1e-3: 40, same held-out error); null: no check
max_ridge: 1.0          # the largest ridge the conditioning refits may use (units of the fit's ridge)
