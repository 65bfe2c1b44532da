# the functional gradient, projected in H onto the basis (§3.1)
_target_: kernel_rl.optim.VanillaDirection
eps: ${compression.eps}
