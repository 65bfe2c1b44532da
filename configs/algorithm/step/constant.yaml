# eta
_target_: kernel_rl.optim.ConstantStep
eta: 1.0
