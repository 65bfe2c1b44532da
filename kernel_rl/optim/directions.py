"""Search directions in H, solved on a basis of B centres from the design Phi_tb = k(y_t, c_b)
(``kernel_rl.rkhs.design.Design``).

- ``VanillaDirection`` (``vanilla``): d = the projection of g onto span{k(c_b, .)} (§3.1,
  compress first): alpha = (K_CC + eps I)^-1 g(c), with g(c) = Phi^T beta.
- ``NaturalDirection`` (``natural``): d = F^-1 g within the basis (the paper's §2.2 future work,
  Kakade's natural gradient in H): with per-step Fisher weights W_t (``HeadGeometry.fisher``),
  alpha = (Phi^T W Phi / n + lambda K_CC)^-1 Phi^T beta, n the number of trajectories.

A direction declares what it needs (``needs_fisher``) and whether it is g itself on g's own
centres (``identity_on_samples``: then ``basis=samples`` needs no solve). Directions register
under their ``name`` (``DIRECTIONS``); ``configs/algorithm/direction/*.yaml`` build them by
``_target_``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor

from kernel_rl.optim.steps import is_number
from kernel_rl.registry import Registry
from kernel_rl.rkhs.compression import _cholesky
from kernel_rl.rkhs.design import Design
from kernel_rl.rkhs.expansion import EXACT, SumRule

__all__ = ["Direction", "VanillaDirection", "NaturalDirection", "DIRECTIONS"]

DIRECTIONS: Registry[Direction] = Registry("direction", package=__package__)


class Direction:
    """``solve(...) -> alpha [B, A]``: the direction's coefficients on the basis."""

    name: ClassVar[str]
    #: the direction needs the head's Fisher weights W_t at the samples
    needs_fisher: ClassVar[bool] = False
    #: the optional ``FunctionalGradient`` fields it reads
    needs: ClassVar[frozenset[str]] = frozenset()
    #: on g's own centres the direction is g itself (``basis=samples`` allowed)
    identity_on_samples: ClassVar[bool] = False
    #: random draws (the optimizer's generator when None)
    generator: torch.Generator | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        DIRECTIONS.add(cls)

    def solve(
        self,
        design: Design,
        beta: Tensor,
        fisher: Tensor | None,
        scale: Tensor | None,
        sums: SumRule = EXACT,
    ) -> Tensor:
        """alpha [B, A] (float64) for the gradient sum_t beta_t k(y_t, .), beta [N, A], on the
        design's samples [N, d] and basis [B, d]; ``fisher`` [N, A, A] and ``scale`` [N] (1/n)
        when ``needs_fisher``; the plain kernel sums of a design not held by ``sums``."""
        raise NotImplementedError


class VanillaDirection(Direction):
    """The functional gradient, projected in H onto the basis (O(N B))."""

    name = "vanilla"
    identity_on_samples = True

    def __init__(self, eps: float = 1e-8):
        if not (is_number(eps) and eps >= 0 and math.isfinite(eps)):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.eps = float(eps)

    def solve(self, design, beta, fisher, scale, sums=EXACT) -> Tensor:
        k_cc = design.kernel.gram(design.basis, design.basis)
        return torch.cholesky_solve(design.cross(beta, sums), _cholesky(k_cc, self.eps))

    def __repr__(self) -> str:
        return f"VanillaDirection(eps={self.eps})"


class NaturalDirection(Direction):
    """F^-1 g in the basis: alpha = (Phi^T W Phi / n + lambda K_CC)^-1 Phi^T beta (O(N B A^2)).

    With ``fisher_samples``, the Fisher term Phi^T W Phi (an average over steps) is estimated on
    that many steps drawn uniformly (unbiased, rescaled); g's term Phi^T beta always uses them all.
    """

    name = "natural"
    needs_fisher = True
    needs = frozenset({"outputs", "scale"})

    def __init__(
        self,
        fisher_regularization: float = 1e-3,
        fisher_samples: int | None = None,
        generator: torch.Generator | None = None,
    ):
        if not (is_number(fisher_regularization) and fisher_regularization > 0
                and math.isfinite(fisher_regularization)):  # fmt: skip
            raise ValueError(
                f"fisher_regularization must be a finite number > 0, got {fisher_regularization!r}"
            )
        if fisher_samples is not None and not (
            is_number(fisher_samples)
            and math.isfinite(fisher_samples)
            and fisher_samples == int(fisher_samples) >= 1
        ):
            raise ValueError(f"fisher_samples must be a positive integer, got {fisher_samples!r}")
        self.fisher_regularization = float(fisher_regularization)
        self.fisher_samples, self.generator = fisher_samples, generator

    def solve(self, design, beta, fisher, scale, sums=EXACT) -> Tensor:
        if fisher is None or scale is None:
            raise ValueError("the natural direction needs the Fisher weights and their scale")
        weights = fisher * scale[:, None, None]
        n = design.shape[0]
        if self.fisher_samples is None or n <= self.fisher_samples:
            cross, gram = design.moments(beta, weights)  # one pass
            assert cross is not None
        else:
            cross = design.cross(beta, sums)
            idx = torch.randperm(n, generator=self.generator)[: self.fisher_samples]
            idx = idx.to(weights.device)
            gram = design.rows(idx).gram(weights[idx] * (n / idx.numel()))
        b, a = cross.shape
        k_cc = design.kernel.gram(design.basis, design.basis)
        m = gram.reshape(b * a, b * a).clone()
        m += self.fisher_regularization * torch.kron(k_cc, torch.eye(a, dtype=m.dtype))
        alpha = torch.cholesky_solve(cross.reshape(b * a, 1), _cholesky(m, 0.0))
        return alpha.reshape(b, a)

    def __repr__(self) -> str:
        return (
            f"NaturalDirection(fisher_regularization={self.fisher_regularization}, "
            f"fisher_samples={self.fisher_samples})"
        )
