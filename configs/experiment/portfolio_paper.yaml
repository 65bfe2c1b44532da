# @package _global_
# §4.2: the stochastic-volatility portfolio, small position changes, the modified Sharpe ratio as
# the (path-dependent) reward; learning curve against buy-and-hold, the best fixed level and the
# capped Merton rule, all on the same held-out paths (reports/README.md, "Portfolio").
# The learner is the best row of that report's lever table: the paper's vanilla functional
# gradient (no critic, total returns), with
# - an input-driven baseline (algorithm.baseline=reference): each path's return minus what
#   buy-and-hold under the same moves earned on the same market path (the env's
#   reference_reward), which removes the market's own noise from the gradient;
# - a wide batch at linear cost: 512 paths, g projected in H onto 1000 visited points;
# - a decaying step: an RKHS-norm step delta / (1 + k / decay_steps).
defaults:
  - override /env: portfolio
  - override /critic: none
  - override /algorithm/direction: vanilla
  - override /algorithm/step: norm_decay_narrow  # delta 2.0, its measured radius (default: 5.0)

env:
  batch_size: 512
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
  baseline: reference
  basis: batch
  basis_size: 1000
  reject_worse: false  # measured without step rejection (reports/README.md)
eval:
  episodes: 10000   # held-out paths: the paired comparison needs them (issue [portfolio])
  every: 5
