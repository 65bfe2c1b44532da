# §5: a kernel value function (kernel ridge regression in the kernel group's RKHS) fitted on the
# batch by fitted TD(lambda): `sweeps` rounds of GAE targets from the current fit, then a refit.
# Its GAE advantages carry credit across the state space (algorithm.baseline: critic).
name: kernel
