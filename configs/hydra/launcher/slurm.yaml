# Slurm through submitit (`pip install -e ".[distributed]"`):
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=<partition> \
#       hydra.launcher.timeout_min=60 seed=0,1,2,3
# One job per sweep point, cpus_per_task CPUs each (= its torch threads); logs and submission
# files in <sweep dir>/.submitit/<job id>/, results in <sweep dir>/<job number>/.
# Same keys as hydra/launcher=submitit_slurm; submitit_local runs the same code path here.
defaults:
  - submitit_slurm
timeout_min: 60
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
