# @package _global_
# §4.1: 2 actions, -1 out of the back, discounted +1 at the top, batch algorithm with compression;
# evaluated greedily from the standard start (-0.5, 0) against the reference optimum (102 steps).
defaults:
  - override /env: mountain_car
  - override /compression: random

kernel:
  lengthscale: 0.2
algorithm:
  iterations: 40
  gamma: 0.99
  returns: reward_to_go
  step: norm
  delta: 5.0
env:
  batch_size: 32
  max_steps: 400
eval:
  every: 5
