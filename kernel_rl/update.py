"""The functional update f <- c f + eta g, c = 1 - eta lambda (paper eq. 2), with compression.

Norm regularisation -lambda/2 ||f||^2 adds -lambda f to the functional gradient, so a step of
size eta shrinks every old coefficient by c = 1 - eta lambda before the new kernels are added.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import Tensor

from kernel_rl.compression import Compressor, merge_duplicates
from kernel_rl.kernel_sum.dense import inner_product
from kernel_rl.rkhs import RKHSFunction

__all__ = ["StepSize", "FunctionalUpdate", "rkhs_norm"]


def rkhs_norm(function: RKHSFunction, centres: Tensor, coefficients: Tensor) -> float:
    """||sum_j b_j k(c_j, .)||_H for terms given as tensors (with ``function``'s kernel)."""
    c, b = centres.to(function.centres), coefficients.to(function.centres)
    return float(inner_product(function.kernel, c, b, c, b, function.block).clamp_min(0).sqrt())


class StepSize:
    """The step rule for eta.

    - ``constant``: eta_k = eta;
    - ``decay``: eta_k = eta / (1 + k / decay_steps) ** decay_power;
    - ``norm``: eta_k = delta / ||g_k||_H, a step of fixed length delta in H;
    - ``norm_decay``: a step of length delta / (1 + k / decay_steps) ** decay_power in H.
    """

    def __init__(
        self,
        rule: Literal["constant", "decay", "norm"] = "constant",
        eta: float = 1.0,
        decay_steps: float = 10.0,
        decay_power: float = 1.0,
        delta: float = 1.0,
    ):
        if rule not in ("constant", "decay", "norm", "norm_decay"):
            raise ValueError(f"rule must be constant, decay, norm or norm_decay, got {rule!r}")
        for name, value in (("eta", eta), ("decay_steps", decay_steps), ("delta", delta)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if decay_power < 0:
            raise ValueError(f"decay_power must be >= 0, got {decay_power}")
        self.rule, self.eta, self.delta = rule, float(eta), float(delta)
        self.decay_steps, self.decay_power = float(decay_steps), float(decay_power)

    @property
    def needs_norm(self) -> bool:
        return self.rule.startswith("norm")

    def __call__(self, iteration: int, gradient_norm: float | None = None) -> float:
        decay = (1 + iteration / self.decay_steps) ** -self.decay_power
        if self.rule == "constant":
            return self.eta
        if self.rule == "decay":
            return self.eta * decay
        length = self.delta * (decay if self.rule == "norm_decay" else 1.0)
        return length / gradient_norm if gradient_norm and gradient_norm > 0 else 0.0


class FunctionalUpdate:
    """One functional gradient-ascent step on an ``RKHSFunction``, in place.

    Identical centres are merged first (exactly), then the optional compressions run.

    Args:
        step: the step rule.
        regularization: lambda >= 0 (c = 1 - eta lambda must stay in (0, 1]).
        compressor: compresses f + eta g to its budget (None: f must have the capacity).
        gradient_compressor: compresses g itself before the step (None: g as it is).
    """

    def __init__(
        self,
        step: StepSize | None = None,
        regularization: float = 0.0,
        compressor: Compressor | None = None,
        gradient_compressor: Compressor | None = None,
    ):
        if regularization < 0:
            raise ValueError(f"regularization must be >= 0, got {regularization}")
        self.step = step or StepSize()
        self.regularization = float(regularization)
        self.compressor, self.gradient_compressor = compressor, gradient_compressor

    @torch.no_grad()
    def __call__(
        self, function: RKHSFunction, gradient: TensorDictBase, iteration: int
    ) -> dict[str, float]:
        """f <- c f + eta g for g = sum_t gradient["coefficients"][t] k(gradient["centres"][t], .).

        Returns statistics: eta, shrink, gradient_norm (when computed), the relative residuals of
        both compressions and the kernel count after the step.
        """
        centres, coefficients = gradient["centres"], gradient["coefficients"]
        stats: dict[str, float] = {}
        centres, coefficients = merge_duplicates(
            centres.to(function.centres), coefficients.to(function.centres)
        )
        if self.gradient_compressor is not None:
            g = self.gradient_compressor(function.kernel, centres, coefficients)
            centres, coefficients = g.centres, g.coefficients
            stats["gradient_residual"] = g.relative_residual
        norm = rkhs_norm(function, centres, coefficients) if self.step.needs_norm else None
        eta = self.step(iteration, norm)
        shrink = 1.0 - eta * self.regularization
        if not 0 < shrink <= 1:
            raise ValueError(f"eta * regularization = {eta * self.regularization} must be < 1")
        all_centres = torch.cat([function.active_centres, centres.to(function.centres)])
        all_coefficients = torch.cat(
            [shrink * function.active_coefficients, eta * coefficients.to(function.centres)]
        )
        all_centres, all_coefficients = merge_duplicates(all_centres, all_coefficients)
        if self.compressor is not None:
            f = self.compressor(function.kernel, all_centres, all_coefficients)
            all_centres, all_coefficients = f.centres, f.coefficients
            stats["policy_residual"] = f.relative_residual
        function.assign_(all_centres, all_coefficients)
        stats.update({"eta": eta, "shrink": shrink, "num_kernels": float(function.num_kernels)})
        if norm is not None:
            stats["gradient_norm"] = norm
        return stats
