# @package _global_
# Trained on gymnasium's start distribution and rewards (3 actions, wall, -1 per step) plus a
# potential-based energy shaping term (c = 10, gamma 0.99: Ng et al. 1999, it leaves the optimal
# policies unchanged), evaluated on gymnasium's own, unmodified MountainCar-v0 through torchrl's
# GymEnv (its 200-step limit and rewards). The learner is the default one (natural direction on
# the 25 x 25 grid, KL step, kernel critic with GAE) with a smaller trust region (max_kl 0.1) on
# a narrow batch: 30 x 8 cars x 200 steps = 48,000 env steps, inside the 50k budget.
defaults:
  - override /env: mountain_car_gym
  - override /algorithm/step: kl_narrow  # max_kl 0.1, its measured radius (default: 0.2)

env:
  eval_name: MountainCar-v0
  eval_options: {}
  batch_size: 8
  max_steps: 200
  options:
    shaping: 10.0  # its gamma is algorithm.gamma (0.99)
kernel:
  lengthscale: 0.2
algorithm:
  iterations: 30
  gamma: 0.99
  reject_worse: false  # measured without step rejection (reports/README.md)
eval:
  episodes: 100
