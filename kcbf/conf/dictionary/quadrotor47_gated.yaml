# Two blocks of the paper's 47 quadrotor functions blended by altitude (kcbf/dictionaries/gated.py): one fitted
# on all data (the near-ground block: the ground effect), one on z > 0.5 m only, where least squares on all
# data bends the altitude dynamics to mimic the ground effect (a hovering quadrotor drifts ~9 cm per metre of
# altitude over 1 s). Blend: a C^1 smoothstep in z at 0.5 m, width 5 cm.
_target_: kcbf.dictionaries.factories.gated
base: {_target_: kcbf.dictionaries.factories.handcrafted, variant: 47}
coord: 2               # altitude z
edges: [0.5]           # m
width: 0.05            # m
fit_bands: [[null, null], [0.5, null]]   # per block: the samples (by their z) its EDMD is fitted on
