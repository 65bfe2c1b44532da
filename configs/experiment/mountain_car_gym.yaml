# @package _global_
# Trained on gymnasium's start distribution and rewards (3 actions, wall, -1 per step), evaluated
# on gymnasium's own MountainCar-v0 through torchrl's GymEnv (its 200-step limit).
# The learner of the first reproduction (not re-tuned since): the vanilla update, g itself with a
# step of fixed RKHS norm, no critic.
defaults:
  - override /env: mountain_car_gym
  - override /critic: none

env:
  eval_name: MountainCar-v0
  eval_options: {}
  batch_size: 32
  max_steps: 200
kernel:
  lengthscale: 0.2
algorithm:
  iterations: 7     # 7 x 32 x 200 = 44,800 env steps: inside the 50k budget of the target
  gamma: 0.99
  direction: vanilla
  basis: samples
  step: norm
  delta: 5.0
eval:
  episodes: 100
