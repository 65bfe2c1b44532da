# §3.1: a random subset of the kernels, then the RKHS least-squares projection.
name: random
