"""Evaluation backends for kernel sums f(y) = sum_i a_i k(c_i, y)."""

from kernel_rl.kernel_sum.dense import dense_kernel_sum, inner_product
from kernel_rl.kernel_sum.tree import KDTree, tree_supports

__all__ = ["KDTree", "dense_kernel_sum", "inner_product", "tree_supports"]
