# The quadrotor world WITH the unmodelled ground effect (landing scenario 3's data; SPEC §3). Same constants.
defaults:
  - quadrotor
  - _self_

ground_effect: true
