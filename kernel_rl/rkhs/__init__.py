"""The RKHS machinery: kernels, functions of H and the sums that evaluate them.

- ``kernels``: positive-definite kernels (each class registered, rebuilt from a saved config);
- ``function.RKHSFunction``: a policy's f = sum_i a_i k(c_i, .), fixed capacity, updated in
  place (its buffers are the policy's state);
- ``expansion.KernelExpansion``: a transient sum of kernels (a gradient, a direction) with the
  plain kernel sums of an update (``SumRule``);
- ``design.Design``: the design matrix Phi of an update and every product with it;
- ``compression``: basis selection and the least-squares projection in H (§3.1);
- ``kernel_sum``: fast kernel sums (dense, cutoff grid, kd-tree) behind one error contract.
"""
