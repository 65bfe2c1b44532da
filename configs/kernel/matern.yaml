_target_: kernel_rl.rkhs.kernels.MaternKernel
lengthscale: 0.3
nu: 2.5
