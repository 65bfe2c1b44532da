_target_: kernel_rl.kernels.RBFKernel
lengthscale: 0.1    # in normalised observation units (the obs box mapped to [-1, 1]^d)
