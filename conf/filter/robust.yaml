# Robust Koopman CBF-QP (eq. 15 over error balls)
alpha: 1.0
robust: true          # false: the non-robust QP (comparison only)
sample_margin: auto   # auto: max speed * Ts / 2 (Assumption 1)
slack_cost: 1.0e6
slack_tol: 1.0e-6
ood: warn             # warn | refuse
backend: active_set   # active_set (exact dual active set; Clarabel when it needs the slack) | clarabel | cvxpy
deadline: null        # seconds: a QP slower than this is not used (backup applied); null = no limit
certificate: sound   # landing filter: sound (error bound) | statistical (conformal margins, if trained) | none
# multi-agent only (scenario.type=swarm, kcbf.safety.multi_agent.DecentralisedCBFFilter)
max_neighbours: null  # the largest QP holds max_neighbours (K+1) pair rows; null = N - 1 (never exceeded)
prune: true           # leave out neighbours too far to matter within the horizon (rule in the module docstring)
