"""Sparse compression of RKHS functions (paper §3.1): choose a basis, then project by least squares.

Given g = sum_j b_j k(y_j, .) and a basis {y~_i}, the closest function in H to g within
span{k(y~_i, .)} has coefficients alpha = (K' + eps I)^{-1} g(y~) with K'_il = k(y~_i, y~_l)
(eps = 0 is the exact projection; eps > 0 regularises an ill-conditioned K'). The relative
residual ||g~ - g||_H / ||g||_H is reported with every compression.

Basis selection:
- ``RandomSubset``: a uniform random subset of g's centres (the paper's choice).
- ``GreedyBasis``: greedy projection pursuit (kernel matching pursuit with back-fitting, computed
  as a pivoted Cholesky factorisation driven by g): at each step the centre whose kernel most
  reduces the residual norm, r(y)^2 / (k(y,y) - ||P k(y,.)||^2), until the relative residual
  reaches ``tol`` or the basis reaches ``budget``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from kernel_rl.registry import Registry
from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum, inner_product
from kernel_rl.rkhs.kernels import Kernel

__all__ = [
    "COMPRESSORS", "Compressed", "project", "merge_duplicates", "RandomSubset", "GreedyBasis",
    "Compressor",
]  # fmt: skip


#: the ``compression`` group's options by name (``none``: no compression)
COMPRESSORS: Registry[Compressor] = Registry("compression", package=__package__, optional=True)


@dataclass
class Compressed:
    """A compressed function: centres [B, d], coefficients [B, A], relative residual in H."""

    centres: Tensor
    coefficients: Tensor
    relative_residual: float


def merge_duplicates(centres: Tensor, coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """Sum the coefficients of identical centres: the same function, fewer kernels (lossless)."""
    unique, inverse = torch.unique(centres, dim=0, return_inverse=True)
    if unique.shape[0] == centres.shape[0]:
        return centres, coefficients
    merged = coefficients.new_zeros(unique.shape[0], coefficients.shape[1]).index_add_(
        0, inverse, coefficients
    )
    return unique, merged


def _cholesky(k: Tensor, eps: float) -> Tensor:
    """Cholesky of K + eps I, adding jitter (relative to the diagonal) until it succeeds."""
    scale = float(k.diagonal().mean()) if k.numel() else 1.0
    jitter = eps
    for _ in range(8):
        a = k.clone()
        a.diagonal().add_(jitter)
        factor, info = torch.linalg.cholesky_ex(a)
        if int(info) == 0:
            return factor
        jitter = max(jitter * 100, 1e-10 * scale)
    raise RuntimeError("kernel matrix of the basis is not positive definite even with jitter")


def project(
    kernel: Kernel, centres: Tensor, coefficients: Tensor, basis: Tensor, eps: float = 1e-8
) -> Compressed:
    """Least-squares projection in H of g = sum_j b_j k(c_j, .) onto span{k(basis_i, .)}.

    Args:
        kernel: k.
        centres, coefficients: g's terms, [N, d] and [N, A].
        basis: [B, d].
        eps: ridge added to K' before the Cholesky solve.
    """
    g_basis = dense_kernel_sum(kernel, centres, coefficients, basis)  # g(y~) [B, A]
    g_norm2 = inner_product(kernel, centres, coefficients, centres, coefficients)
    k_bb = kernel.gram(basis, basis)
    alpha = torch.cholesky_solve(g_basis, _cholesky(k_bb, eps))
    res2 = g_norm2 - 2 * (alpha * g_basis).sum() + (alpha * (k_bb @ alpha)).sum()
    rel = math.sqrt(max(float(res2), 0.0) / float(g_norm2)) if float(g_norm2) > 0 else 0.0
    return Compressed(basis, alpha, rel)


class Compressor:
    """Basis selection + projection with a kernel budget. Call: (kernel, centres, coefficients).

    Each subclass is an option of the ``compression`` group, registered in ``COMPRESSORS`` under
    its ``name`` and built from its config node by ``from_config``."""

    name: ClassVar[str]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        COMPRESSORS.add(cls)

    @classmethod
    def from_config(
        cls, node: Mapping[str, Any], budget: int, generator: torch.Generator | None = None
    ) -> Compressor:
        """The option built from its ``compression`` node (``eps``, and its own keys)."""
        raise NotImplementedError

    def __init__(self, budget: int, eps: float = 1e-8):
        if int(budget) != budget or budget < 1:
            raise ValueError(f"budget must be a positive integer, got {budget}")
        if eps < 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        self.budget, self.eps = int(budget), float(eps)

    def select(self, kernel: Kernel, centres: Tensor, coefficients: Tensor) -> Tensor:
        """Indices [B] of the basis among the centres."""
        raise NotImplementedError

    def needed(self, num_kernels: int) -> bool:
        return num_kernels > self.budget

    @torch.no_grad()
    def __call__(self, kernel: Kernel, centres: Tensor, coefficients: Tensor) -> Compressed:
        if not self.needed(centres.shape[0]):
            return Compressed(centres, coefficients, 0.0)
        idx = self.select(kernel, centres, coefficients)
        if idx.numel() == 0:  # g = 0: nothing to keep
            return Compressed(centres[:0], coefficients[:0], 0.0)
        return project(kernel, centres, coefficients, centres[idx], self.eps)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(budget={self.budget}, eps={self.eps})"


class RandomSubset(Compressor):
    """A uniform random subset of ``budget`` centres, then the projection."""

    name = "random"

    @classmethod
    def from_config(
        cls, node: Mapping[str, Any], budget: int, generator: torch.Generator | None = None
    ) -> Compressor:
        return cls(budget, node["eps"], generator)

    def __init__(self, budget: int, eps: float = 1e-8, generator: torch.Generator | None = None):
        super().__init__(budget, eps)
        self.generator = generator

    def select(self, kernel: Kernel, centres: Tensor, coefficients: Tensor) -> Tensor:
        perm = torch.randperm(centres.shape[0], generator=self.generator)
        return perm[: self.budget].to(centres.device)


class GreedyBasis(Compressor):
    """Greedy basis selection until a relative residual ``tol`` or ``budget`` kernels.

    With ``tol > 0`` it compresses whenever that saves kernels, even under the budget.
    """

    name = "greedy"

    @classmethod
    def from_config(
        cls, node: Mapping[str, Any], budget: int, generator: torch.Generator | None = None
    ) -> Compressor:
        return cls(budget, node["tol"], node["eps"])

    def __init__(self, budget: int, tol: float = 0.0, eps: float = 1e-8):
        super().__init__(budget, eps)
        if not 0 <= tol < 1:
            raise ValueError(f"tol must be in [0, 1), got {tol}")
        self.tol = float(tol)

    def needed(self, num_kernels: int) -> bool:
        return self.tol > 0 or num_kernels > self.budget

    def select(self, kernel: Kernel, centres: Tensor, coefficients: Tensor) -> Tensor:
        n = centres.shape[0]
        r = dense_kernel_sum(kernel, centres, coefficients, centres)  # residual at candidates
        res2 = float((r * coefficients).sum())  # ||g - P g||^2, P = 0 so far
        target = self.tol**2 * res2
        cond = kernel.diag(centres).clone()  # k(y,y) - ||P k(y,.)||^2
        steps = min(self.budget, n)
        basis_rows = centres.new_zeros(steps, n)  # orthonormal basis e_j evaluated at centres
        chosen: list[int] = []
        for s in range(steps):
            if res2 <= target:
                break
            score = (r * r).sum(1) / cond.clamp_min(1e-300)
            score[cond <= 1e-12 * float(kernel.diag(centres[:1]))] = -1.0
            if chosen:
                score[torch.tensor(chosen, device=centres.device)] = -1.0
            p = int(score.argmax())
            if score[p] < 0:
                break
            kp = kernel.gram(centres[p : p + 1], centres)[0]
            v = (kp - basis_rows[:s].T @ basis_rows[:s, p]) / math.sqrt(float(cond[p]))
            basis_rows[s] = v
            cond -= v * v
            c = v @ coefficients  # <g, e_s>_H per output
            r -= v[:, None] * c[None, :]
            res2 -= float((c * c).sum())
            chosen.append(p)
        return torch.tensor(chosen, dtype=torch.long, device=centres.device)

    def __repr__(self) -> str:
        return f"GreedyBasis(budget={self.budget}, tol={self.tol}, eps={self.eps})"
