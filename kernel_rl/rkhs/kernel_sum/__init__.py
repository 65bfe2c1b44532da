"""Evaluation backends for kernel sums f(y) = sum_i a_i k(c_i, y)."""

from kernel_rl.rkhs.kernel_sum.backends import Backend, kernel_sum
from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum, inner_product
from kernel_rl.rkhs.kernel_sum.grid import GridSum, cutoff_radius
from kernel_rl.rkhs.kernel_sum.tree import KDTree, tree_supports

__all__ = [
    "Backend", "GridSum", "KDTree", "cutoff_radius", "dense_kernel_sum", "inner_product",
    "kernel_sum", "tree_supports",
]  # fmt: skip
