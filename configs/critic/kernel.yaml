# @package _global_
# kernel ridge regression of returns on observations as the baseline (sets algorithm.baseline=critic)
critic:
  name: kernel
  advantage: mc
  ridge: 1.0e-04   # per sample: alpha = (K_nb^T K_nb / N + ridge K_bb)^-1 K_nb^T y / N
  budget: 500
  lengthscale: 0.3
algorithm:
  baseline: critic
