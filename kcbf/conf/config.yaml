# kcbf: one config tree for train.py and eval.py.
# Data flow: system -> backup -> data -> dictionary -> edmd -> bound -> (checkpoint) -> filter -> scenario
defaults:
  - system: dubins           # dynamics (task side; a plug-in: system._target_=mymod.MyRobot)
  - backup: brake_and_turn   # backup policy pi whose closed loop is learned (backup._target_=mymod.MyBackup)
  - data: dubins_box         # simulated backup trajectories from a box Omega (or data.path=FILE)
  - dictionary: handcrafted  # the paper's lift; or monomial, neural, eigenfunction (learned)
  - edmd: ridge              # closed-form least squares head
  - trainer: default         # learned dictionaries: differentiable EDMD head, early stopping, checkpoints
  - bound: nearest_anchor    # certified k-step error bound
  - filter: robust           # safety filter by kind: robust (one robot) | swarm | landing
  - scenario: obstacle_sim   # closed-loop evaluation scenario (a plug-in: scenario._target_)
  - logger: tensorboard      # one SummaryWriter per run, in the run folder
  - _self_
  - experiment: null         # named setups of the paper, e.g. experiment=dubins_obstacle
  - override hydra/launcher: local  # -m sweeps run in parallel (joblib); hydra/launcher=slurm for a cluster

seed: 0
horizon: 16        # K: predicted backup steps of Ts (16 x 0.1 s = 1.6 s, enough to stop from v_max)
checkpoint: null   # eval.py: path to a controller.pt written by train.py
overwrite: false   # a run folder (hydra.run.dir) holding outputs of an earlier run is refused; true: delete
                   # those outputs (controller.pt, dataset.npz, metrics, rollouts, figures, trainer/, train/,
                   # tb/; never .hydra/ or *.log) first
progress: true     # tqdm progress bars
mc:                # montecarlo.py (swarm scenarios): seeded episodes with random start perturbations
  episodes: 50
  start_noise: {position: 0.03, heading: 0.12}  # m (uniform in a disc), rad (uniform in +-)
device: auto       # auto (cuda when torch sees a GPU, else cpu) | cpu | cuda: where learned dictionaries
                   # train (checkpoints are always CPU tensors)
threads: null      # torch CPU threads for the whole run (null: torch's default; training uses trainer.threads)

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${hydra.job.name}/${now:%Y-%m-%d}/${now:%H-%M-%S}  # hydra.job.name: the sweeper resolves it before HydraConfig exists
    subdir: ${hydra:job.num}
