# Robust Koopman CBF-QP of one robot (eq. 15 over error balls; kcbf/safety/filter.py), for scenario=obstacles
_target_: kcbf.safety.filter.RobustCBFFilter
alpha: 1.0            # class-K gain of the obstacle and terminal rows
robust: true          # false: the non-robust QP (comparison only)
sample_margin: auto   # auto: max speed * Ts / 2 (Assumption 1)
slack_cost: 1.0e6
slack_tol: 1.0e-6     # relative row tolerance of the certificate (kcbf/safety/certify.py), in [0, 1e-3]
ood: warn             # warn | refuse
backend: daqp         # daqp (exact, dual active set in C; Clarabel if it needs the slack) | active_set | clarabel | cvxpy
deadline: null        # seconds: a QP slower than this is not used (backup applied); null = no limit
require: null        # least certificate kind accepted: certified | pac | statistical | estimated (null: any);
                     # unmet, the backup at every step (kcbf/bounds/kinds.py)
