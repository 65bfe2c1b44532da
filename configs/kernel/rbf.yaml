_target_: kernel_rl.rkhs.kernels.RBFKernel
# in normalised observation units (the obs box mapped to [-1, 1]^d); fill: 2.5 / basis_size^(1/d),
# 1.25 x the spacing of algorithm.basis_size points filling the box (0.1 for d = 2, 0.29 for
# d = 3, 0.86 for d = 6)
lengthscale: fill   # or auto: per dimension, fill x the first batch's spread there (ARD)
