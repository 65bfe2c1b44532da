# F^-1 g within the basis: the natural functional gradient (§2.2)
_target_: kernel_rl.optim.NaturalDirection
fisher_regularization: 1.0e-03
fisher_samples: null   # estimate the Fisher term on this many steps (null: all of them)
