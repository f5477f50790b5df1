# Decentralised robust CBF-QPs, one per robot (paper V.B; kcbf/safety/multi_agent.py), for scenario=swarm
_target_: kcbf.safety.multi_agent.DecentralisedCBFFilter
alpha: 1.0            # class-K gain of the obstacle and terminal rows
pair_alpha: ${.alpha} # class-K gain of the robot-robot rows
robust: true
sample_margin: auto
slack_cost: 1.0e6
slack_tol: 1.0e-6
ood: warn
backend: daqp         # daqp | active_set (the same exact path, hand-written) | clarabel | cvxpy
deadline: null
max_neighbours: null  # the largest QP holds max_neighbours (K+1) pair rows; null = N - 1 (never exceeded)
prune: true           # leave out neighbours too far to matter within the horizon (rule in the module docstring)
travel_bound: auto    # auto: max_speed (K + 1) Ts, the distance a robot covers within the horizon
drop_redundant: true  # leave out pair rows every input of the box meets (exact)
require: null        # least certificate kind accepted: certified | pac | statistical | estimated (null: any);
                     # unmet, the backup at every step (kcbf/bounds/kinds.py)
