"""Kernel ridge regression in a basis, solved by sketch-preconditioned conjugate gradients.

The subset-of-regressors fit minimises J(alpha) = ||Phi alpha - y||^2 / N + ridge alpha^T K alpha
for a design Phi [N, B] (``Design``) and the basis's Gram K [B, B]: its normal equations are
A alpha = c with A = Phi^T Phi / N + ridge K and c = Phi^T y / N. Forming A costs N B^2 (one
Gram); ``SketchedRidge`` forms instead P = Phi_S^T Phi_S / m + ridge K from m rows S drawn
uniformly (an unbiased estimate of A, m B^2) and runs conjugate gradients on the exact system
preconditioned by P: each iteration is one Phi a and one Phi^T v (O(N B)).

The fitted values' error is estimated a posteriori: for any alpha, with alpha* the exact solution,

    ||Phi (alpha - alpha*)||^2 / N  <=  (alpha - alpha*)^T A (alpha - alpha*)  =  r^T A^-1 r

(r = c - A alpha), and CG stops once r^T P^-1 r, its estimate of that excess objective (exact
up to the spread of P^-1 A's eigenvalues about 1, so an estimate, not a guarantee), is below
(tol * RMS(y))^2: the solution is then within about tol of the exact fit in RMS relative to the
targets' RMS (the tests hold it within 1.5 tol against an exact minimiser).

Mixed precision (a float32 Gram refined in float64) does not serve here: the systems of a
random basis of visited states are near-singular (cond(A) ~ 1e12 on the default run's batches:
its kernels overlap along the trajectories), so refinement from a float32 factor diverges;
the sketch keeps every product in float64.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from kernel_rl.rkhs.compression import _cholesky
from kernel_rl.rkhs.design import Design

__all__ = ["RidgeSolution", "SketchedRidge", "conjugate_gradients", "ridge_system"]


def ridge_system(gram: Tensor, n: int, ridge: float, k_bb: Tensor) -> Tensor:
    """A = gram / n + ridge K_bb, with a jitter of 1e-10 of its mean diagonal (the basis's
    kernels may coincide: visited states repeat)."""
    a = gram / n + ridge * k_bb
    a.diagonal().add_(1e-10 * a.diagonal().mean())
    return a


@dataclass
class RidgeSolution:
    """alpha [B, 1], the fitted values Phi alpha [N, 1], the CG iterations taken, the estimate
    r^T P^-1 r of the excess objective (which bounds the fitted values' mean squared error
    against the exact fit), and whether it met the tolerance."""

    alpha: Tensor
    fitted: Tensor
    iterations: int
    estimate: float
    converged: bool


class SketchedRidge:
    """The ridge fit on a held design by CG, preconditioned by the Gram of ``rows`` sampled rows.

    Args:
        design: Phi, held (CG reads it once per iteration); its products are float64 (exact
            products of the held entries, float32 or float64).
        k_bb: the basis's Gram K [B, B].
        ridge: lambda > 0 (per sample, as ``KernelRidgeCritic``).
        rows: m, the sketch's rows (all N when m >= N: P = A, solved by its factor alone).
        generator: the rows' draw.
    """

    def __init__(
        self,
        design: Design,
        k_bb: Tensor,
        ridge: float,
        rows: int,
        generator: torch.Generator | None = None,
    ):
        if not design.held:
            raise ValueError("SketchedRidge needs a held design (Design(hold=True))")
        if rows < 1:
            raise ValueError(f"rows must be >= 1, got {rows}")
        self.design, self.ridge, self.k_bb = design, float(ridge), k_bb.double()
        n = design.shape[0]
        if rows >= n:
            gram = design.gram(products=torch.float64)[:, 0, :, 0]
            m = n
        else:
            idx = torch.randperm(n, generator=generator)[:rows].to(design.samples.device)
            gram = design.rows(idx).gram(products=torch.float64)[:, 0, :, 0]
            m = rows
        self.rows = m
        self.factor = _cholesky(ridge_system(gram, m, self.ridge, self.k_bb), 0.0)

    def operator(self, alpha: Tensor) -> tuple[Tensor, Tensor]:
        """(A alpha, Phi alpha) for alpha [B, 1]."""
        gram_alpha, fitted = self.design.normal(alpha)
        return gram_alpha / self.design.shape[0] + self.ridge * (self.k_bb @ alpha), fitted

    def solve(
        self,
        target: Tensor,
        tol: float = 1e-3,
        max_iterations: int = 100,
        start: Tensor | None = None,
    ) -> RidgeSolution:
        """CG on A alpha = Phi^T y / N from ``start`` (P^-1 c when None) until the estimate of the
        fitted values' mean squared error is <= (tol RMS(y))^2, at most ``max_iterations``
        iterations (``converged`` False beyond)."""
        phi, n = self.design, self.design.shape[0]
        y = target.reshape(-1, 1).double()
        c = phi.cross(y) / n
        goal = (tol * float(y.square().mean().sqrt())) ** 2
        if self.rows == n:  # P = A: the factor solves the system itself
            alpha = torch.cholesky_solve(c, self.factor)
            return RidgeSolution(alpha, phi.apply(alpha), 0, 0.0, True)
        start = torch.cholesky_solve(c, self.factor) if start is None else start.double()
        alpha, fitted, iterations, rz = conjugate_gradients(
            self.operator, c, self.factor, goal, max_iterations, start
        )
        return RidgeSolution(alpha, fitted, iterations, rz, rz <= goal)


def conjugate_gradients(
    operator: Callable[[Tensor], tuple[Tensor, Tensor]],
    rhs: Tensor,
    factor: Tensor,
    goal: float,
    max_iterations: int,
    start: Tensor,
) -> tuple[Tensor, Tensor, int, float]:
    """CG on A x = rhs preconditioned by P = factor factor^T (a Cholesky factor), from ``start``
    until r^T P^-1 r <= ``goal`` or ``max_iterations``. ``operator(x) -> (A x, L x)`` for a
    linear map L whose value at the solution CG also tracks (the fitted values Phi x), so that
    no extra pass computes it. Returns (x, L x, iterations, r^T P^-1 r)."""
    x = start.clone()
    a_x, tracked = operator(x)
    r = rhs - a_x
    z = torch.cholesky_solve(r, factor)
    rz = float((r * z).sum())
    p, iterations = z.clone(), 0
    while rz > goal and iterations < max_iterations:
        a_p, l_p = operator(p)
        curvature = float((p * a_p).sum())
        if not curvature > 0:  # A is not positive definite along p (rounding): stop here
            break
        step = rz / curvature
        x += step * p
        tracked += step * l_p
        r -= step * a_p
        z = torch.cholesky_solve(r, factor)
        rz, previous = float((r * z).sum()), rz
        p = z + (rz / previous) * p
        iterations += 1
    return x, tracked, iterations, max(rz, 0.0)
