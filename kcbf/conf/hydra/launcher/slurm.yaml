# The same sweeps on a SLURM cluster through Hydra's submitit launcher (pip install 'kcbf[slurm]'):
#   python train.py -m hydra/launcher=slurm dictionary=handcrafted,monomial,neural seed=0,1,2 \
#       hydra.launcher.partition=cpu
# Every job is one sbatch array task; its run folder is the usual multirun/<job>/<date>/<time>/<num>/.
defaults:
  - submitit_slurm
  - _self_
timeout_min: 60
nodes: 1
tasks_per_node: 1
cpus_per_task: 2
gpus_per_node: 0      # with device=cuda, ask for 1
mem_gb: 8
partition: null       # set to your cluster's partition
array_parallelism: 64
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
