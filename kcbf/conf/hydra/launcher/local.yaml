# Local parallel sweeps through Hydra's joblib launcher (the default for -m):
#   python train.py -m dictionary=handcrafted,monomial,neural seed=0,1,2
defaults:
  - joblib
n_jobs: -1            # one job per CPU core
