"""The functional optimizer: f <- c f + eta d, with a search direction d and a step rule.

A batch gives the functional gradient g = sum_t beta_t k(y_t, .) (``FunctionalReinforceLoss``)
at N visited points. The optimizer never touches g's N x N Gram matrix: it picks a basis of B
centres (``Basis``) and works with the design matrix Phi_tb = k(y_t, c_b) only, so one update
costs O(N B) kernel evaluations (plus O(B^3) for a B x B solve):

- ``VanillaDirection``: d = the projection of g onto span{k(c_b, .)} (§3.1, compress first):
  alpha = (K_CC + eps I)^-1 g(c), with g(c) = Phi^T beta.
- ``NaturalDirection``: d = F^-1 g within the basis (the paper's §2.2 future work, Kakade's
  natural gradient in H): with per-step Fisher weights W_t (``HeadGeometry.fisher``),
  alpha = (Phi^T W Phi / n + lambda K_CC)^-1 Phi^T beta, n the number of trajectories.

Step rules (the step length eta along d):

- ``constant`` eta; ``decay`` eta / (1 + k / decay_steps) ** decay_power;
- ``norm``: eta = delta / ||d||_H (a step of length delta in H); ``norm_decay``: delta decays;
- ``kl``: a trust region, eta such that the batch's mean KL(mu_old || mu_new) = max_kl: the
  closed form eta = sqrt(2 max_kl / mean_t dv_t^T W_t dv_t) of the quadratic model (dv = d(y_t)),
  corrected on the exact KL of the batch by bisection, then halved until the importance-weighted
  surrogate sum_t w_t mu_new(u_t|y_t) / mu_old(u_t|y_t) does not decrease;
- ``kl_adaptive``: the same step within a radius r that the outcome of the last step adapts, as
  a classical trust-region method does (Nocedal & Wright, Alg. 4.1, with the measured change of
  the return standing in for its ratio of actual to predicted decrease). Before each step the
  optimizer ``observe``s the returns of a fresh batch from the policy the last step made:
  z = (mean_k - mean_{k-1}) / sqrt(se_k^2 + se_{k-1}^2); z > 1 (the step helped, beyond the
  noise) grows r by ``kl_growth``, z < -1 (it hurt) shrinks r by it, else r stays; r starts at
  ``max_kl`` and stays within [max_kl / kl_span, max_kl * kl_span].

With ``reject_worse`` (any rule), a step after which the return fell beyond the noise (z < -1)
is rejected, as a trust-region method rejects a step whose actual decrease is too small: the
training loop restores the policy the step started from and the next batch is drawn from it again.

Norm regularisation -lambda/2 ||f||^2 shrinks the old coefficients by c = 1 - eta lambda (eq. 2).
The new f (old kernels plus B basis kernels, duplicates merged) is compressed to its budget by the
``compressor`` (the projection solved in float64), whose relative residual is reported.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
from tensordict import TensorDictBase
from torch import Tensor

from kernel_rl.compression import Compressor, _cholesky, merge_duplicates
from kernel_rl.expansion import EXACT, KernelExpansion, SumRule, basis_moments, design_apply
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.rkhs import RKHSFunction

__all__ = [
    "Basis",
    "VanillaDirection",
    "NaturalDirection",
    "StepRule",
    "FunctionalOptimizer",
    "StepName",
    "STEPS",
]

StepName = Literal["constant", "decay", "norm", "norm_decay", "kl", "kl_adaptive"]
STEPS: tuple[str, ...] = get_args(StepName)


class Basis:
    """The B centres the direction is solved on.

    - ``"batch"``: a uniform random subset of the gradient's distinct centres (any d);
    - ``"samples"``: g's own (distinct) centres, so the vanilla direction is g itself, exactly;
      its norm costs O(N^2): the paper's unprojected update, for small batches only;
    - ``"grid"``: a regular grid of ``round(size ** (1/d))`` points per dimension over the
      normalised observation box [-1, 1]^d (d <= 3): the same centres every iteration, so f never
      holds more than B kernels and needs no compression.
    """

    def __init__(
        self,
        kind: Literal["samples", "batch", "grid", "auto"] = "batch",
        size: int = 500,
        generator: torch.Generator | None = None,
    ):
        if kind not in ("samples", "batch", "grid", "auto"):
            raise ValueError(f"basis must be samples, batch, grid or auto, got {kind!r}")
        if int(size) != size or size < 1:
            raise ValueError(f"basis size must be a positive integer, got {size}")
        self.kind, self.size, self.generator = kind, int(size), generator

    def is_grid(self, d: int) -> bool:
        """Whether the basis in dimension d is the grid (which does not depend on the points)."""
        return self.kind == "grid" or (self.kind == "auto" and d <= 3)

    def __call__(self, centres: Tensor) -> Tensor:
        """[B, d] basis centres for a gradient with distinct centres [N, d]."""
        d = centres.shape[1]
        if self.is_grid(d):
            if d > 3:
                raise ValueError(f"basis=grid needs d <= 3, got d={d}: use basis=batch")
            per = max(2, round(self.size ** (1 / d)))
            axis = torch.linspace(-1, 1, per, dtype=centres.dtype, device=centres.device)
            return torch.cartesian_prod(*[axis] * d).reshape(-1, d)
        perm = torch.randperm(centres.shape[0], generator=self.generator)[: self.size]
        return centres[perm.to(centres.device)]


class VanillaDirection:
    """The functional gradient, projected in H onto the basis (O(N B))."""

    def __init__(self, eps: float = 1e-8):
        self.eps = float(eps)

    def solve(self, kernel, samples, beta, basis, fisher, scale, sums=EXACT) -> Tensor:
        """alpha [B, A] (float64); g at the basis by the kernel sums of ``sums``."""
        moments = basis_moments(kernel, samples, basis, beta, sums=sums)
        k_cc = kernel.gram(basis.double(), basis.double())
        return torch.cholesky_solve(moments.cross, _cholesky(k_cc, self.eps))


class NaturalDirection:
    """F^-1 g in the basis: alpha = (Phi^T W Phi / n + lambda K_CC)^-1 Phi^T beta (O(N B A^2)).

    With ``fisher_samples``, the Fisher term Phi^T W Phi (an average over steps) is estimated on
    that many steps drawn uniformly (unbiased, rescaled); g's term Phi^T beta always uses them all.
    """

    def __init__(
        self,
        fisher_regularization: float = 1e-3,
        fisher_samples: int | None = None,
        generator: torch.Generator | None = None,
    ):
        if not (fisher_regularization > 0 and math.isfinite(fisher_regularization)):
            raise ValueError(f"fisher_regularization must be > 0, got {fisher_regularization}")
        if fisher_samples is not None and (
            int(fisher_samples) != fisher_samples or fisher_samples < 1
        ):
            raise ValueError(f"fisher_samples must be a positive integer, got {fisher_samples}")
        self.fisher_regularization = float(fisher_regularization)
        self.fisher_samples, self.generator = fisher_samples, generator

    def solve(self, kernel, samples, beta, basis, fisher, scale, sums=EXACT) -> Tensor:
        """alpha [B, A] (float64); with ``fisher_samples``, g at the basis by ``sums``."""
        weights = fisher * scale[:, None, None]
        n = samples.shape[0]
        if self.fisher_samples is None or n <= self.fisher_samples:
            moments = basis_moments(kernel, samples, basis, beta, weights)
            cross, gram = moments.cross, moments.gram
        else:
            idx = torch.randperm(n, generator=self.generator)[: self.fisher_samples]
            idx = idx.to(samples.device)
            cross = basis_moments(kernel, samples, basis, beta, sums=sums).cross
            sub = basis_moments(
                kernel, samples[idx], basis, beta[idx], weights[idx] * (n / idx.numel())
            )
            gram = sub.gram
        assert gram is not None  # weights were given
        b, a = cross.shape
        k_cc = kernel.gram(basis.double(), basis.double())
        m = gram.reshape(b * a, b * a).clone()
        m += self.fisher_regularization * torch.kron(k_cc, torch.eye(a, dtype=m.dtype))
        alpha = torch.cholesky_solve(cross.reshape(b * a, 1), _cholesky(m, 0.0))
        return alpha.reshape(b, a)


class StepRule:
    """The step length eta along a direction (see the module docstring for the rules)."""

    def __init__(
        self,
        rule: StepName = "norm",
        eta: float = 1.0,
        delta: float = 1.0,
        decay_steps: float = 10.0,
        decay_power: float = 1.0,
        max_kl: float = 0.1,
        line_search_steps: int = 10,
        kl_growth: float = 2.0,
        kl_span: float = 16.0,
        reject_worse: bool = False,
    ):
        if rule not in STEPS:
            raise ValueError(f"step must be one of {', '.join(STEPS)}, got {rule!r}")
        for name, value in (
            ("eta", eta),
            ("delta", delta),
            ("decay_steps", decay_steps),
            ("max_kl", max_kl),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (decay_power >= 0 and math.isfinite(decay_power)):
            raise ValueError(f"decay_power must be finite and >= 0, got {decay_power}")
        for name, value in (("kl_growth", kl_growth), ("kl_span", kl_span)):
            if not (value >= 1 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and >= 1, got {value}")
        self.rule, self.eta, self.delta = rule, float(eta), float(delta)
        self.decay_steps, self.decay_power = float(decay_steps), float(decay_power)
        self.max_kl, self.line_search_steps = float(max_kl), int(line_search_steps)
        self.kl_growth, self.kl_span = float(kl_growth), float(kl_span)
        self.reject_worse = bool(reject_worse)
        self.radius = self.max_kl  # the trust region's KL radius (adapted by kl_adaptive)
        self.last: tuple[float, float] | None = None  # (mean, standard error) last observed

    @property
    def needs_fisher(self) -> bool:
        return self.rule.startswith("kl")

    @property
    def observes(self) -> bool:
        """Whether ``observe`` acts (kl_adaptive or reject_worse)."""
        return self.rule == "kl_adaptive" or self.reject_worse

    def observe(self, returns: Tensor) -> dict[str, float]:
        """Judge the last step by the returns [n] of a fresh batch (one per episode, n >= 2) from
        the policy it made, against those of the last accepted policy's batch:
        z = (mean - mean_ref) / sqrt(se^2 + se_ref^2). ``kl_adaptive`` grows its radius when
        z > 1 and shrinks it when z < -1; with ``reject_worse``, z < -1 rejects the step
        (``rejected`` 1: the caller restores the policy it started from, and the reference stays).
        Returns ``max_kl`` (the radius for the next step), ``return_z`` and ``rejected``; {} when
        the rule neither adapts nor rejects."""
        if not self.observes:
            return {}
        returns = returns.detach().double().flatten()
        if returns.numel() < 2 or not torch.isfinite(returns).all():
            raise ValueError(f"observe needs >= 2 finite returns, got {returns.tolist()[:5]}")
        now = (float(returns.mean()), float(returns.std() / math.sqrt(returns.numel())))
        z = 0.0
        if self.last is not None:
            noise = math.hypot(now[1], self.last[1])
            change = now[0] - self.last[0]
            z = change / noise if noise > 0 else 2.0 * ((change > 0) - (change < 0))
            if self.rule == "kl_adaptive" and z > 1:
                self.radius = min(self.radius * self.kl_growth, self.max_kl * self.kl_span)
            elif self.rule == "kl_adaptive" and z < -1:
                self.radius = max(self.radius / self.kl_growth, self.max_kl / self.kl_span)
        rejected = self.reject_worse and z < -1
        if not rejected:
            self.last = now
        return {"max_kl": self.radius, "return_z": z, "rejected": float(rejected)}

    def state_dict(self) -> dict:
        return {"radius": self.radius, "last": self.last}

    def load_state_dict(self, state: dict) -> None:
        self.radius = float(state["radius"])
        self.last = None if state["last"] is None else tuple(state["last"])

    @property
    def needs_norm(self) -> bool:
        return self.rule.startswith("norm")

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        """eta before any line search."""
        decay = (1 + iteration / self.decay_steps) ** -self.decay_power
        if self.rule == "constant":
            return self.eta
        if self.rule == "decay":
            return self.eta * decay
        if self.needs_fisher:
            return math.sqrt(2 * self.radius / fisher_quadratic) if fisher_quadratic > 0 else 0.0
        length = self.delta * (decay if self.rule == "norm_decay" else 1.0)
        return length / norm if norm > 0 else 0.0

    def __repr__(self) -> str:
        return f"StepRule({self.rule!r}, eta={self.eta}, delta={self.delta}, max_kl={self.max_kl})"


class FunctionalOptimizer:
    """Gradient ascent on an ``RKHSFunction`` from functional gradients, in place.

    Args:
        function: the policy's f (its buffers are written in place).
        geometry: the policy head's ``HeadGeometry`` (Fisher weights, exact KL, log-probs).
        direction: ``VanillaDirection`` or ``NaturalDirection``.
        step: the ``StepRule``.
        basis: the ``Basis`` the direction is solved on.
        regularization: lambda >= 0 of the norm penalty (c = 1 - eta lambda; eta is capped at
            0.999 / lambda so that c stays > 0, reported as ``eta_capped``).
        compressor: compresses the new f to its budget (None: f must have the capacity).
        generator: the optimizer's own random generator (basis and compression draws); its state
            is part of ``state_dict``.
        sums: how the update's plain kernel sums run (g at the basis, d at the samples, norms).
            By default: exact, unless the function's backend is ``grid`` or ``auto``; then
            ``auto`` within the function's ``atol`` (the cutoff grid where it is faster: its
            achieved error is far below its bound, unlike the kd-tree's, which stays exact here).

    ``step(gradient)`` reads a TensorDict [N] with ``centres`` [N, d], ``coefficients`` [N, A]
    (beta_t) and, for the natural direction or the KL step, ``values`` [N, A] (f(y_t) + any parametric part), ``action``, ``weight`` [N] (the
    surrogate's per-sample weight, for the KL line search) and ``scale`` [N] (1/n, the Fisher's
    normalisation); ``FunctionalReinforceLoss`` writes all of them.
    """

    def __init__(
        self,
        function: RKHSFunction,
        geometry: HeadGeometry,
        direction: VanillaDirection | NaturalDirection | None = None,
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
        self.step_rule = step or StepRule()
        self.generator = generator if generator is not None else torch.Generator()
        self.basis = basis or Basis(generator=self.generator)
        if self.basis.generator is None:
            self.basis.generator = self.generator
        if isinstance(self.direction, NaturalDirection) and self.direction.generator is None:
            self.direction.generator = self.generator
        self.regularization = float(regularization)
        self.compressor = compressor
        self.sums = sums or SumRule(
            "auto" if function.backend in ("grid", "auto") else "dense", function.atol
        )
        self.iteration = 0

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

    def observe(self, returns: Tensor) -> dict[str, float]:
        """The step rule's ``observe``: returns [n] of a fresh batch from the current f."""
        return self.step_rule.observe(returns)

    # ------------------------------------------------------------------- step
    @torch.no_grad()
    def step(self, gradient: TensorDictBase) -> dict[str, float]:
        """One update of f from a batch's gradient table; returns statistics. Raises
        ``FloatingPointError`` (f unchanged) on a non-finite gradient, direction, step or
        result: an update is never skipped silently."""
        f, kernel = self.function, self.function.kernel
        samples = gradient["centres"].to(f.centres.dtype)
        beta = gradient["coefficients"].double()
        self._check_finite("functional-gradient coefficients", beta)
        natural = isinstance(self.direction, NaturalDirection)
        fisher = values = scale = None
        if natural or self.step_rule.needs_fisher:
            values, scale = gradient["values"], gradient["scale"].double()
            fisher = self.geometry.fisher(values).double()
            values = values.double()
        if self.basis.kind == "samples":
            if natural:
                raise ValueError("direction=natural needs basis=batch or grid, not samples")
            basis, alpha = merge_duplicates(samples.double(), beta)
        else:
            # a grid ignores the points; a random basis draws from the distinct ones
            points = samples if self.basis.is_grid(samples.shape[1]) else samples.unique(dim=0)
            # in f's dtype first, so that the same basis point merges with f's kernel exactly
            basis = self.basis(points.double()).to(f.centres.dtype).double()
            alpha = self.direction.solve(kernel, samples, beta, basis, fisher, scale, self.sums)
        norm = (
            KernelExpansion(kernel, basis, alpha).norm(self.sums)
            if self.step_rule.needs_norm
            else 0.0
        )
        quad = float("nan")
        dv = None
        if fisher is not None:
            dv = design_apply(kernel, samples, basis, alpha, sums=self.sums)  # d(y_t) [N, A]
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
        if self.step_rule.needs_fisher and eta > 0 and dv is not None and values is not None:
            eta, kl = self._trust_region(eta, values, dv, gradient)
            stats["kl"] = kl
        if fisher is not None:
            stats["fisher_quadratic"] = quad
        if not math.isfinite(eta):
            raise FloatingPointError(
                f"non-finite step size eta={eta} at iteration {self.iteration}"
            )
        if eta * self.regularization >= 1:  # 1 - eta lambda <= 0 would flip or erase f
            eta = (1 - 1e-3) / self.regularization
            stats["eta_capped"] = 1.0
        shrink = 1.0 - eta * self.regularization
        centres = torch.cat([f.active_centres.double(), basis.double()])
        coefficients = torch.cat([shrink * f.active_coefficients.double(), eta * alpha])
        centres, coefficients = merge_duplicates(centres, coefficients)
        if self.compressor is not None:
            compressed = self.compressor(kernel, centres, coefficients)
            centres, coefficients = compressed.centres, compressed.coefficients
            stats["policy_residual"] = compressed.relative_residual
        self._check_finite("updated coefficients of f", coefficients.to(f.coefficients.dtype))
        f.assign_(centres, coefficients)
        self.iteration += 1
        stats.update({"eta": eta, "shrink": shrink, "num_kernels": float(f.num_kernels)})
        return stats

    def _check_finite(self, what: str, x: Tensor) -> None:
        if not torch.isfinite(x).all():
            bad = int((~torch.isfinite(x)).sum())
            raise FloatingPointError(
                f"{bad} non-finite {what} at iteration {self.iteration} (f left unchanged)"
            )

    def _new_values(self, eta: float, values: Tensor, dv: Tensor) -> Tensor:
        return (1 - eta * self.regularization) * values + eta * dv

    def _trust_region(
        self, eta: float, values: Tensor, dv: Tensor, gradient: TensorDictBase
    ) -> tuple[float, float]:
        """eta with mean KL = the radius on the batch (bisection on the exact KL from the quadratic
        model's eta), then halved until the importance-weighted surrogate does not decrease."""
        g, target = self.geometry, self.step_rule.radius

        def kl(e: float) -> float:
            return float(g.kl(values, self._new_values(e, values, dv)).mean())

        lo, hi = 0.0, eta
        for _ in range(30):  # bracket: KL is increasing along the ray
            if kl(hi) >= target:
                break
            lo, hi = hi, 2 * hi
        for _ in range(40):
            mid = (lo + hi) / 2
            if kl(mid) > target:
                hi = mid
            else:
                lo = mid
        eta = lo if lo > 0 else hi
        action, weight = gradient["action"], gradient["weight"].double()
        old_lp = g.log_prob(values, action).double()

        def surrogate(e: float) -> float:
            new_lp = g.log_prob(self._new_values(e, values, dv), action).double()
            return float((weight * (new_lp - old_lp).exp()).sum())

        base = float(weight.sum())
        for _ in range(self.step_rule.line_search_steps):
            if surrogate(eta) >= base:
                break
            eta /= 2
        else:
            eta = 0.0
        return eta, kl(eta)
