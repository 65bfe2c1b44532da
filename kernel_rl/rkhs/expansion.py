"""Kernel expansions g = sum_j b_j k(c_j, .) and how an update's kernel sums run.

``KernelExpansion`` is the value type of a search direction: centres [N, d], coefficients [N, A]
and the kernel, with its exact RKHS inner product and norm. Its plain kernel sums run as a
``SumRule`` says: exact and dense by default, or through another ``kernel_sum`` backend. The
products of an update with its design matrix are ``kernel_rl.rkhs.design.Design``'s.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from kernel_rl.rkhs.kernel_sum.backends import Backend, check_tolerance, kernel_sum
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["EXACT", "KernelExpansion", "SumRule"]


@dataclass(frozen=True)
class SumRule:
    """How an update's kernel sums run: ``kernel_sum`` with this ``backend`` and ``atol`` (per
    unit of sum |b|; ``auto`` takes the cutoff grid where it is faster, see
    ``kernel_rl.rkhs.kernel_sum.backends``)."""

    backend: Backend = "dense"
    atol: float = 0.0

    def __post_init__(self):
        check_tolerance(self.backend, self.atol, 0.0)

    def __call__(
        self, kernel: Kernel, centres: Tensor, coefficients: Tensor, queries: Tensor, block: int
    ) -> Tensor:
        """sum_j coefficients[j] k(centres[j], queries[i]) [M, A], in float64."""
        backend = self.backend if self.atol > 0 else "dense"  # no index for an exact sum
        c, a, q = centres.double(), coefficients.double(), queries.double()
        return kernel_sum(kernel, c, a, q, backend=backend, atol=self.atol, block=block)


#: exact dense sums
EXACT = SumRule()


@dataclass
class KernelExpansion:
    """g = sum_j coefficients[j] . k(centres[j], .): centres [N, d], coefficients [N, A]."""

    kernel: Kernel
    centres: Tensor
    coefficients: Tensor

    def __post_init__(self):
        if self.centres.ndim != 2 or self.coefficients.ndim != 2:
            raise ValueError("centres must be [N, d] and coefficients [N, A]")
        if self.centres.shape[0] != self.coefficients.shape[0]:
            raise ValueError(
                f"{self.centres.shape[0]} centres but {self.coefficients.shape[0]} coefficients"
            )

    @property
    def num_kernels(self) -> int:
        return self.centres.shape[0]

    def inner(self, other: KernelExpansion, sums: SumRule = EXACT) -> Tensor:
        """<g, h>_H = sum_i h_i . g(c'_i) (O(N M) kernel evaluations when exact)."""
        values = sums(self.kernel, self.centres, self.coefficients, other.centres, DEFAULT_BLOCK)
        return (values * other.coefficients.double()).sum()

    def norm(self, sums: SumRule = EXACT) -> float:
        """||g||_H."""
        return float(self.inner(self, sums).clamp_min(0).sqrt())
