_target_: kernel_rl.kernels.MaternKernel
lengthscale: 0.3
nu: 2.5
