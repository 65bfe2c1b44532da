"""The functional optimizer: f <- c f + eta d, with a search direction d and a step rule.

A batch gives the functional gradient g = sum_t beta_t k(y_t, .) (``FunctionalReinforceLoss``)
at N visited points. The optimizer never touches g's N x N Gram matrix: it picks a basis of B
centres (``Basis``) and works with the design matrix Phi_tb = k(y_t, c_b) only, so one update
costs O(N B) kernel evaluations (plus O(B^3) for a B x B solve). The design is one
``kernel_rl.rkhs.design.Design`` per step: the direction's products and the step's d(y_t) read
it, and a learner may hand in the iteration's design (the critic's, with ``critic.basis=policy``).
The seconds of each phase are ``timings`` (direction, step, compression).

The direction (``directions``), the basis it is solved on (``bases``) and the step length
(``steps``) are strategies that declare what they need; the optimizer computes only that.

Norm regularisation -lambda/2 ||f||^2 shrinks the old coefficients by c = 1 - eta lambda (eq. 2).
The new f (old kernels plus B basis kernels, duplicates merged) is compressed to its budget by the
``compressor`` (the projection solved in float64), whose relative residual is reported.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from kernel_rl.gradient import FunctionalGradient, require
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim.bases import Basis, RandomBasis
from kernel_rl.optim.directions import Direction, VanillaDirection
from kernel_rl.optim.steps import KLStep, NormStep, StepRule
from kernel_rl.rkhs.compression import Compressor, merge_duplicates
from kernel_rl.rkhs.design import Design
from kernel_rl.rkhs.expansion import KernelExpansion, SumRule
from kernel_rl.rkhs.function import RKHSFunction
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK
from kernel_rl.timing import Stopwatch

__all__ = ["FunctionalOptimizer", "SolvedDirection"]

#: the trust region's step meets the radius to this relative tolerance, from below
KL_RTOL = 1e-3


class SolvedDirection(NamedTuple):
    """A direction on its basis: basis [B, d], alpha [B, A] (float64) and, where the direction
    or the step needs the Fisher term, the Fisher weights [N, A, A], the values f(y_t) plus any
    parametric part and f's own values [N, A] at the samples (else None)."""

    basis: Tensor
    alpha: Tensor
    fisher: Tensor | None
    values: Tensor | None
    f_values: Tensor | None
    #: the design it was solved on (None: the direction is g itself)
    design: Design | None


class FunctionalOptimizer:
    """Gradient ascent on an ``RKHSFunction`` from functional gradients, in place.

    Args:
        function: the policy's f (its buffers are written in place).
        geometry: the policy head's ``HeadGeometry`` (Fisher weights, exact KL, log-probs).
        direction: a ``Direction`` (default: vanilla).
        step: a ``StepRule`` (default: ``NormStep``).
        basis: the ``Basis`` the direction is solved on (default: 500 random visited points).
        regularization: lambda >= 0 of the norm penalty (c = 1 - eta lambda; eta is capped at
            0.999 / lambda so that c stays > 0, reported as ``eta_capped``).
        compressor: compresses the new f to its budget (None: f must have the capacity).
        generator: the optimizer's own random generator (basis and compression draws); its state
            is part of ``state_dict``.
        sums: how the update's plain kernel sums run (g at the basis, d at the samples, norms).
            By default: exact, unless the function's backend is ``grid`` or ``auto``; then
            ``auto`` within the function's ``atol`` (the cutoff grid where it is faster: its
            achieved error is far below its bound, unlike the kd-tree's, which stays exact here).

    ``step(gradient)`` reads a ``kernel_rl.gradient.FunctionalGradient`` [N]: ``centres``
    [N, d], ``coefficients`` [N, A] (beta_t) and the optional fields its strategies declare
    (``needs``: the natural direction ``outputs`` and ``scale``, the KL step ``outputs`` and, for
    its line search, ``action`` and ``weight``). ``check(provides, producer)`` refuses, before
    any step, a producer that lacks one; ``FunctionalReinforceLoss`` provides all of them, a
    ``FunctionCapture`` all but ``action`` and ``weight``, ``OnlineGPOMDP`` none.
    """

    def __init__(
        self,
        function: RKHSFunction,
        geometry: HeadGeometry,
        direction: Direction | None = None,
        step: StepRule | None = None,
        basis: Basis | None = None,
        regularization: float = 0.0,
        compressor: Compressor | None = None,
        generator: torch.Generator | None = None,
        sums: SumRule | None = None,
    ):
        if not (regularization >= 0 and math.isfinite(regularization)):
            raise ValueError(f"regularization must be finite and >= 0, got {regularization}")
        self.function, self.geometry = function, geometry
        self.direction = direction or VanillaDirection()
        self.step_rule = step or NormStep()
        self.generator = generator if generator is not None else torch.Generator()
        self.basis = basis or RandomBasis(generator=self.generator)
        if self.basis.own_centres and not self.direction.identity_on_samples:
            raise ValueError(
                f"{self.direction!r} is solved on a basis: use basis=batch or grid, not "
                f"{self.basis.name}"
            )
        for strategy in (self.basis, self.direction):
            if strategy.generator is None:
                strategy.generator = self.generator
        self.regularization = float(regularization)
        self.compressor = compressor
        self.sums = sums or SumRule(
            "auto" if function.backend in ("grid", "auto") else "dense", function.atol
        )
        self.iteration = 0
        #: seconds of the last step's phases: direction, step, compression
        self.timings = Stopwatch()

    @property
    def needs(self) -> frozenset[str]:
        """The optional ``FunctionalGradient`` fields the direction and the step rule read."""
        return self.direction.needs | self.step_rule.needs

    def check(self, provides: frozenset[str] | set[str], producer: str) -> None:
        """ValueError naming the strategy and ``producer`` when the strategies need a field of
        the gradient that ``producer`` does not provide (``provides``)."""
        for strategy in (self.direction, self.step_rule):
            require(strategy.needs, provides, repr(strategy), producer)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "generator": self.generator.get_state(),
            "step_rule": self.step_rule.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])
        if "step_rule" in state:  # files written before the adaptive trust region had none
            self.step_rule.load_state_dict(state["step_rule"])

    def assess(self, returns: Tensor) -> dict[str, float]:
        """The step rule's ``assess``: returns [n] of a fresh batch from the current f."""
        return self.step_rule.assess(returns)

    # ------------------------------------------------------------------- step
    @torch.no_grad()
    def step(
        self,
        gradient: FunctionalGradient,
        design: Design | None = None,
        anchor: tuple[Tensor, float] | None = None,
    ) -> dict[str, float]:
        """One update of f from a batch's gradient table; returns statistics. ``design``: the
        iteration's design (``design``), used where it is the design of the gradient's centres
        (else its basis, in a design of the centres). ``anchor`` = (values [N, A], radius): a
        second trust region, the mean KL from the policy whose values at the samples these are
        (the one a batch's first step started from) kept <= radius too (a trust-region rule
        only; reported as ``anchor_kl``). Raises ``FloatingPointError`` (f unchanged) on a
        non-finite gradient, direction, step or result: an update is never skipped silently."""
        f, kernel = self.function, self.function.kernel
        if anchor is not None and not self.step_rule.needs_fisher:
            raise ValueError(f"an anchor trust region needs a KL step rule, not {self.step_rule!r}")
        watch = self.timings = Stopwatch(f.centres.device)
        with watch("direction"):
            d = self._direction(gradient, design)
        with watch("step"):
            eta, stats = self._step_length(gradient, d, anchor)
        shrink = 1.0 - eta * self.regularization
        centres = torch.cat([f.active_centres.double(), d.basis.double()])
        coefficients = torch.cat([shrink * f.active_coefficients.double(), eta * d.alpha])
        with watch("compression"):
            centres, coefficients = merge_duplicates(centres, coefficients)
            if self.compressor is not None:
                compressed = self.compressor(kernel, centres, coefficients)
                centres, coefficients = compressed.centres, compressed.coefficients
                stats["policy_residual"] = compressed.relative_residual
        self._check_finite("updated coefficients of f", coefficients.to(f.coefficients.dtype))
        f.assign_(centres, coefficients)
        self.step_rule.step_taken()
        self.iteration += 1
        stats.update({"eta": eta, "shrink": shrink, "num_kernels": float(f.num_kernels)})
        return stats

    def _direction(self, gradient: FunctionalGradient, design: Design | None) -> SolvedDirection:
        """The direction of this gradient table on the basis (see ``SolvedDirection``), from
        ``design`` where it is the design of the gradient's centres."""
        f, kernel = self.function, self.function.kernel
        if not isinstance(gradient, FunctionalGradient):
            raise TypeError(
                f"step takes a kernel_rl.gradient.FunctionalGradient, got {type(gradient).__name__}"
            )
        samples = gradient.centres.to(f.centres.dtype)
        beta = gradient.coefficients.double()
        self._check_finite("functional-gradient coefficients", beta)
        fisher = values = f_values = scale = None
        if self.direction.needs_fisher or self.step_rule.needs_fisher:
            values = gradient.field("outputs")
            scale = gradient.field("scale").double() if self.direction.needs_fisher else None
            fisher = self.geometry.fisher(values).double()
            values = values.double()
            # f's own part of the values (without a parametric part): what the shrinkage scales
            f_values = values if gradient.f_values is None else gradient.f_values.double()
        if self.basis.own_centres:  # the direction is g itself
            basis, alpha = merge_duplicates(samples.double(), beta)
            return SolvedDirection(basis, alpha, fisher, values, f_values, None)
        if design is None or not design.matches(kernel, samples):
            design = self.design(samples, None if design is None else design.basis)
        alpha = self.direction.solve(design, beta, fisher, scale, self.sums)
        return SolvedDirection(design.basis, alpha, fisher, values, f_values, design)

    def design(self, samples: Tensor, basis: Tensor | None = None) -> Design:
        """The design of ``samples`` [N, d] (f's inputs) on ``basis``, or on a basis drawn by the
        basis rule (a grid ignores the points; a random basis draws from the distinct ones)."""
        if self.basis.own_centres:
            raise ValueError(f"basis={self.basis.name} has no design: the direction is g itself")
        if basis is None:
            points = samples if self.basis.is_grid(samples.shape[1]) else samples.unique(dim=0)
            # in f's dtype first, so that the same basis point merges with f's kernel exactly
            basis = self.basis(points.double()).to(self.function.centres.dtype)
        return Design(self.function.kernel, samples, basis)

    def _step_length(
        self,
        gradient: FunctionalGradient,
        d: SolvedDirection,
        anchor: tuple[Tensor, float] | None = None,
    ) -> tuple[float, dict[str, float]]:
        """(eta, statistics): the step rule's length along the direction, within the trust
        region where it has one, capped so that the shrinkage 1 - eta lambda stays > 0."""
        basis, alpha, fisher, values, f_values, design = d
        kernel = self.function.kernel
        norm = (
            KernelExpansion(kernel, basis, alpha).norm(self.sums)
            if self.step_rule.needs_norm
            else 0.0
        )
        quad = float("nan")
        dv = None
        if fisher is not None:
            if design is None:  # basis=samples: d's kernels are the samples' (O(N^2) sums)
                samples = gradient.centres.to(basis.dtype)
                design = Design(kernel, samples, basis, hold=False)
            dv = design.apply(alpha, self.sums)  # d(y_t) [N, A]
            quad = float(torch.einsum("na,nab,nb->n", dv, fisher, dv).mean())
        stats = {"basis_size": float(basis.shape[0])}
        if self.step_rule.needs_norm:
            stats["direction_norm"] = norm
        if not math.isfinite(norm) or (fisher is not None and not math.isfinite(quad)):
            raise FloatingPointError(
                f"non-finite direction at iteration {self.iteration}: ||d||_H={norm}, "
                f"d^T F d={quad}"
            )
        eta = self.step_rule.initial(self.iteration, norm, quad)
        if not self.step_rule.needs_fisher:  # (a trust region retreats by its radius)
            eta *= self.step_rule.retreat
        if self.step_rule.needs_fisher and eta > 0 and dv is not None:
            assert values is not None and f_values is not None  # read with the Fisher weights
            rule = self.step_rule
            assert isinstance(rule, KLStep)  # the rules that need the Fisher term are trust regions
            regions: dict[str, tuple] = {"kl": (values, values, f_values, dv, rule.region)}
            if anchor is not None:
                regions["anchor_kl"] = (anchor[0], values, f_values, dv, anchor[1])
            if rule.at_basis:  # the change of f at the basis centres, off the data too
                bf, bp = self.geometry.policy.values(basis.to(self.function.centres.dtype))
                bf = bf.double()
                bv = bf if bp is None else bf + bp.double()
                bd = self.sums(kernel, basis, alpha, basis, DEFAULT_BLOCK)  # d(c_b) = K_bb alpha
                regions["basis_kl"] = (bv, bv, bf, bd, rule.region)
            eta, kls = self._trust_region(eta, regions, gradient)
            stats.update(kls)
        if fisher is not None:
            stats["fisher_quadratic"] = quad
        if not math.isfinite(eta):
            raise FloatingPointError(
                f"non-finite step size eta={eta} at iteration {self.iteration}"
            )
        if eta * self.regularization >= 1:  # 1 - eta lambda <= 0 would flip or erase f
            eta = (1 - 1e-3) / self.regularization
            stats["eta_capped"] = 1.0
        return eta, stats

    def _check_finite(self, what: str, x: Tensor) -> None:
        if not torch.isfinite(x).all():
            bad = int((~torch.isfinite(x)).sum())
            raise FloatingPointError(
                f"{bad} non-finite {what} at iteration {self.iteration} (f left unchanged)"
            )

    def _new_values(self, eta: float, values: Tensor, f_values: Tensor, dv: Tensor) -> Tensor:
        """The values after the step: f shrinks by 1 - eta lambda and moves by eta d; a
        parametric part (``values - f_values``) is not the functional step's."""
        return values - eta * self.regularization * f_values + eta * dv

    def _trust_region(
        self, eta: float, regions: dict[str, tuple], gradient: FunctionalGradient
    ) -> tuple[float, dict[str, float]]:
        """(eta, mean KL of each region): the largest eta along the ray at which every region's
        mean KL is within its radius, one of them meeting it to ``KL_RTOL`` from below (the
        root of the largest excess, each relative to its radius, bracketed from the quadratic
        model's eta and found by the Illinois variant of regula falsi: a handful of KL
        evaluations, not bisection's 40), then halved until the importance-weighted surrogate
        does not decrease. A region is (reference values, values, f's values, d there,
        radius) at its points: ``kl`` the batch's step, ``anchor_kl`` from the policy a batch's
        first step started from, ``basis_kl`` at the basis centres. eta = 0 when a region is
        already at its radius."""
        rule = self.step_rule
        assert isinstance(rule, KLStep)
        g, target = self.geometry, rule.region

        def kls(e: float) -> dict[str, float]:
            return {
                name: float(g.kl(ref, self._new_values(e, v, fv, dv)).mean())
                for name, (ref, v, fv, dv, _) in regions.items()
            }

        def excess(e: float) -> float:
            at = kls(e)
            return max((at[n] - r[-1]) * target / r[-1] for n, r in regions.items())

        f_lo = excess(0.0) if len(regions) > 1 else -target
        if -f_lo <= KL_RTOL * target:  # a region is already at its radius: no step
            return 0.0, kls(0.0)
        lo, hi = 0.0, eta
        for _ in range(30):  # bracket: KL is increasing along the ray
            f_hi = excess(hi)
            if f_hi >= 0:
                break
            lo, f_lo, hi = hi, f_hi, 2 * hi
        side = 0
        for _ in range(60):
            if -f_lo <= KL_RTOL * target or hi - lo <= 1e-12 * hi:
                break
            mid = hi - f_hi * (hi - lo) / (f_hi - f_lo)
            if not lo < mid < hi:  # (rounding) fall back to bisection
                mid = (lo + hi) / 2
            f_mid = excess(mid)
            if f_mid > 0:
                hi, f_hi = mid, f_mid
                f_lo = f_lo / 2 if side == 1 else f_lo  # Illinois: halve the stale end
                side = 1
            else:
                lo, f_lo = mid, f_mid
                f_hi = f_hi / 2 if side == -1 else f_hi
                side = -1
        eta = lo if lo > 0 else hi
        if rule.line_search_steps == 0:  # the trust region's step as it is
            return eta, kls(eta)
        values, _, f_values, dv, _ = regions["kl"]
        action, weight = gradient.field("action"), gradient.field("weight").double()
        old_lp = g.log_prob(values, action).double()

        def surrogate(e: float) -> float:
            new_lp = g.log_prob(self._new_values(e, values, f_values, dv), action).double()
            return float((weight * (new_lp - old_lp).exp()).sum())

        base = float(weight.sum())
        for _ in range(rule.line_search_steps):
            if surrogate(eta) >= base:
                break
            eta /= 2
        else:
            eta = 0.0
        return eta, kls(eta)
