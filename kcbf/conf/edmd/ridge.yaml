# Regularised least squares (eq. 13a)
ridge: 1.0e-9         # Tikhonov weight in unit-RMS feature scaling
increment: true       # fit Z' - Z (the authors' form)
fix_constant: true    # keep the constant feature's row at e_1
max_spectral_radius: null  # refuse to export when rho(A') (A without the constant's 1) exceeds this
spectral_cap: null  # shrink eigenvalues with |lambda| > cap onto |lambda| = cap (stabilises an unstable fit; recorded in the checkpoint)
