# @package _global_
# §4.1: 2 actions, -1 out of the back, discounted +1 at the top; evaluated greedily from the
# standard start (-0.5, 0) against the reference optimum (102 steps) after every iteration.
# The learner is the default one (natural gradient on a 25 x 25 grid of kernels, KL step 0.5
# rather than the default 0.2: its rows were measured with it,
# kernel critic with GAE) on a wide batch: 1024 cars x 400 steps per iteration, half of them from
# (-0.5, 0), half from anywhere (see reports/README.md for the ablation that chose it). The
# critic's fitted-TD sweeps share one basis (chosen on training seeds: reports/README.md).
defaults:
  - override /env: mountain_car
  - override /algorithm/step: kl_wide  # max_kl 0.5, its measured radius (default: 0.2)

env:
  batch_size: 1024
  max_steps: 400
  options:
    start: mixed
kernel:
  lengthscale: 0.1
critic:
  basis: shared
algorithm:
  iterations: 8
  gamma: 0.98
  returns: reward_to_go
  reject_worse: false  # measured without step rejection (reports/README.md)
eval:
  every: 1
