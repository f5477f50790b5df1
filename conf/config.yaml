# kcbf: one config tree for train.py and eval.py.
# Data flow: system -> backup -> data -> dictionary -> edmd -> bound -> (checkpoint) -> filter -> scenario
defaults:
  - system: dubins           # dynamics (task side)
  - backup: brake_and_turn   # backup policy pi whose closed loop is learned
  - data: dubins_box         # simulated backup trajectories from a box Omega (or data.path=FILE)
  - dictionary: handcrafted  # the paper's lift; or monomial
  - edmd: ridge              # closed-form least squares head
  - bound: nearest_anchor    # certified k-step error bound
  - filter: robust           # robust CBF-QP supervisory filter
  - scenario: obstacle_sim   # closed-loop evaluation scenario
  - logger: tensorboard      # one SummaryWriter per run, in the run folder
  - _self_
  - experiment: null         # named setups of the paper, e.g. experiment=dubins_obstacle

seed: 0
horizon: 16        # K: predicted backup steps of Ts (16 x 0.1 s = 1.6 s, enough to stop from v_max)
checkpoint: null   # eval.py: path to a controller.pt written by train.py
progress: true     # tqdm progress bars

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra:job.num}
