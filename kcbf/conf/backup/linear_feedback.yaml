# pi(x) = -K (x - x_ref), clipped to the input bounds (kcbf/backup/linear.py); smooth, no certified flow
# gain (the bound estimates it from true sensitivities and flags it). Shapes depend on the system: set gain
# in the experiment (null: zero feedback, the drift alone must be stable).
_target_: kcbf.backup.LinearFeedback
gain: null
x_ref: null
