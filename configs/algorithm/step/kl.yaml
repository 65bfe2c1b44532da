# a trust region: the batch's mean KL(mu_old || mu_new) = max_kl, then a line search on the surrogate
_target_: kernel_rl.optim.KLStep
max_kl: 0.2   # chosen on training seeds 0-2 (docs/measurements.md, lever maxkl02)
at_basis: false   # the KL at the basis centres within the radius too (off the data)
