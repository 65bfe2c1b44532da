# the trust region, its radius grown (shrunk) by kl_growth after a step that helped (hurt),
# within [max_kl / kl_span, max_kl * kl_span]
_target_: kernel_rl.optim.AdaptiveKLStep
max_kl: 0.5
kl_growth: 2.0
kl_span: 16.0
at_basis: false   # the KL at the basis centres within the radius too (off the data)
