"""Kernel expansions g = sum_j b_j k(c_j, .) and their products with a basis, at linear cost.

``KernelExpansion`` is the value type of a search direction: centres [N, d], coefficients [N, A]
and the kernel, with its exact RKHS inner product and norm. ``basis_moments``
streams the design matrix Phi [N, B] (Phi_tb = k(y_t, c_b)) of N samples against a basis of B
centres in blocks, so every product with it costs O(N B) kernel evaluations and O(block) memory,
never O(N^2): this is what makes the updates of ``kernel_rl.optim`` linear in the batch.
Their plain kernel sums (g at the basis, a direction at the samples, a norm) run as a
``SumRule`` says: exact and dense by default, or through another ``kernel_sum`` backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from kernel_rl.rkhs.kernel_sum.backends import Backend, check_tolerance, kernel_sum
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, no_denormals
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["EXACT", "KernelExpansion", "BasisMoments", "SumRule", "basis_moments", "design_apply"]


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


@dataclass
class BasisMoments:
    """Sums over N samples against a basis C [B, d], in float64.

    Attributes:
        cross: [B, A] sum_t Phi_tb b_t (= g(c_b) for g = sum_t b_t k(y_t, .)).
        gram: [B, A, B, A] sum_t Phi_tb W_t[a, a'] Phi_tb' (None when no weights were given).
    """

    cross: Tensor
    gram: Tensor | None


def _blocks(n: int, b: int, block: int):
    step = max(1, block // max(b, 1))
    return range(0, n, step), step


@torch.no_grad()
def basis_moments(
    kernel: Kernel,
    samples: Tensor,
    basis: Tensor,
    coefficients: Tensor,
    weights: Tensor | None = None,
    block: int = DEFAULT_BLOCK,
    sums: SumRule = EXACT,
) -> BasisMoments:
    """Phi^T b and (with weights W [N, A, A], or [N] for a scalar weight) Phi^T W Phi, streamed.

    Computed in float64 (on 2 CPU cores also faster than float32 here: 0.7 s against 1.4 s for
    N = 1e5, B = 625 with weights), with denormals flushed.

    Args:
        samples: y_t [N, d]. basis: c_b [B, d]. coefficients: b_t [N, A].
        weights: per-sample weight matrices W_t [N, A, A], or [N] (the same weight on every
            output, e.g. 1 for a least-squares fit), or None (no second moment).
        sums: without weights, Phi^T b is the kernel sum g(c_b), run by this rule.
    """
    if weights is None:
        return BasisMoments(sums(kernel, samples, coefficients, basis, block), None)
    n, a = coefficients.shape
    nb = basis.shape[0]
    basis_s, samples = basis.double(), samples.double()
    cross = torch.zeros(nb, a, dtype=torch.float64, device=basis.device)
    gram = torch.zeros(nb, a, nb, a, dtype=torch.float64, device=basis.device)
    starts, step = _blocks(n, nb, block)
    with no_denormals():
        for s in starts:
            phi = kernel.gram(samples[s : s + step], basis_s)  # [n_s, B]
            cross += phi.T @ coefficients[s : s + step].double()
            w = weights[s : s + step].double()
            if w.ndim == 1:
                g = phi.T @ (w[:, None] * phi)
                for i in range(a):
                    gram[:, i, :, i] += g
                continue
            for i in range(a):
                for j in range(a):
                    gram[:, i, :, j] += phi.T @ (w[:, i, j, None] * phi)
    return BasisMoments(cross, gram)


@torch.no_grad()
def design_apply(
    kernel: Kernel,
    samples: Tensor,
    basis: Tensor,
    alpha: Tensor,
    block: int = DEFAULT_BLOCK,
    sums: SumRule = EXACT,
) -> Tensor:
    """Phi alpha = sum_b alpha_b k(c_b, y_t) at every sample: [N, A], float64, O(N B)."""
    return sums(kernel, basis, alpha, samples, block)
