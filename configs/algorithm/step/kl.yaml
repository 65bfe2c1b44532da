# a trust region: the batch's mean KL(mu_old || mu_new) = max_kl, then a line search on the surrogate
_target_: kernel_rl.optim.KLStep
max_kl: 0.5
