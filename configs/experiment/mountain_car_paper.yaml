# @package _global_
# §4.1: 2 actions, -1 out of the back, discounted +1 at the top, batch algorithm with compression;
# evaluated greedily from the standard start (-0.5, 0) against the reference optimum (102 steps).
# Half of each batch starts at (-0.5, 0), half anywhere in the state space (from the fixed start
# alone a random policy meets no reward in 400 steps). Settings from a small sweep
# (kernel.lengthscale 0.1/0.2/0.3, algorithm.delta 2/5/10/20, gamma 0.98/0.99, start
# state_space/mixed), see the closing note of issue 6.
defaults:
  - override /env: mountain_car
  - override /compression: random

env:
  batch_size: 32
  max_steps: 400
  options:
    start: mixed
kernel:
  lengthscale: 0.1
algorithm:
  iterations: 40
  gamma: 0.98
  returns: reward_to_go
  step: norm
  delta: 10.0
eval:
  every: 5
