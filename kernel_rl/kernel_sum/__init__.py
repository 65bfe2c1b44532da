"""Evaluation backends for kernel sums f(y) = sum_i a_i k(c_i, y)."""

from kernel_rl.kernel_sum.dense import dense_kernel_sum

__all__ = ["dense_kernel_sum"]
