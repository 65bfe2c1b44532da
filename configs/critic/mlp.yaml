# @package _global_
# a torchrl ValueOperator MLP as the baseline (sets algorithm.baseline=critic)
critic:
  name: mlp
  advantage: mc
  hidden: [64, 64]
  lr: 0.001
  updates: 5
  sweeps: 1
algorithm:
  baseline: critic
