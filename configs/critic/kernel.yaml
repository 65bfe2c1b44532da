# @package _global_
# kernel ridge regression of returns on observations as the baseline (sets algorithm.baseline=critic)
critic:
  name: kernel
  advantage: mc
  ridge: 0.01
  budget: 500
  lengthscale: 0.3
algorithm:
  baseline: critic
