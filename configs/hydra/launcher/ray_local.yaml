# Ray (`pip install -e ".[distributed]"`): each job is a Ray task on a local Ray instance,
#   python train.py -m hydra/launcher=ray_local seed=0,1,2,3
# or on a running cluster: add hydra.launcher.ray.init.address=auto (or ray://<head>:10001).
# Each job reserves num_cpus CPUs and uses as many torch threads, so Ray runs as many jobs at once
# as the CPUs allow and never oversubscribes them.
defaults:
  - ray
ray:
  init:
    address: null
    include_dashboard: false
  remote:
    num_cpus: 1
