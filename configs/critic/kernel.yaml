# §5: a kernel value function (kernel ridge regression in the kernel group's RKHS) fitted on the
# batch by fitted TD(lambda): `sweeps` rounds of GAE targets from the current fit, then a refit.
# Its GAE advantages carry credit across the state space (algorithm.baseline: critic).
name: kernel
advantage: gae
gae_lambda: 0.95
ridge: 1.0e-04   # per sample: alpha = (K_nb^T K_nb / N + ridge K_bb)^-1 K_nb^T y / N
budget: 625
lengthscale: null  # null: the kernel group's lengthscale
sweeps: 3
stored_batches: 0  # also regress on the last k stored batches (their targets by the current fit)
basis: fresh       # fresh (a random draw per sweep) | shared (one draw, one Gram for all sweeps) | policy (the policy's basis and design)
solver: sketch     # sketch (CG preconditioned by the Gram of sketch_rows sampled rows) | direct (the full Gram)
sketch_rows: 20000
tol: 1.0e-02       # the sketch's fitted values within tol x RMS(target) of the exact fit's (RMS; an estimate)
