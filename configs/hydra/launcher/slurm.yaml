# Slurm through submitit: `pip install hydra-submitit-launcher`, then
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=<partition> seed=0,1,2,3
defaults:
  - submitit_slurm
timeout_min: 60
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
