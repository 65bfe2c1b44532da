# @package _global_
# §4.2: the stochastic-volatility portfolio, small position changes, the modified Sharpe ratio as
# the (path-dependent) reward; learning curve against buy-and-hold and the best fixed level.
# The learner of the first reproduction (kept so that its figures stand): the paper's vanilla
# update, g itself with a step of fixed RKHS norm, and no critic (total returns).
defaults:
  - override /env: portfolio
  - override /critic: none

env:
  batch_size: 128
  options:
    reward: sharpe
policy:
  normalize: none
kernel:
  lengthscale: 0.3
algorithm:
  iterations: 40
  gamma: 1.0
  returns: total
  direction: vanilla
  basis: samples
  step: norm
  delta: 2.0
eval:
  episodes: 10000   # held-out paths: the paired comparison needs them (issue [portfolio])
  every: 5
