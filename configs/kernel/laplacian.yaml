_target_: kernel_rl.kernels.LaplacianKernel
lengthscale: 0.3
