_target_: kernel_rl.rkhs.kernels.LaplacianKernel
lengthscale: 0.3
