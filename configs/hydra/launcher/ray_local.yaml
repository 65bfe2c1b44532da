# Ray: `pip install hydra-ray-launcher`, then
#   python train.py -m hydra/launcher=ray_local seed=0,1,2,3
# (point ray.init at a cluster address to spread the jobs over machines)
defaults:
  - ray
ray:
  init:
    address: null
  remote:
    num_cpus: 2
