"""The functional gradient: one declared type, and a capture that has any loss produce it.

If an objective L depends on f only through its values f(y_t) at the points y_t where the policy
was evaluated, the chain rule and the reproducing property (d f(y) / d f = k(y, .), paper §2.1)
give its functional gradient

    grad_f L = sum_t (dL / d f(y_t)) k(y_t, .),

one kernel per evaluation, whose coefficient autograd computes when f(y_t) is a leaf tensor. The
paper's eq. 1-2 is this identity for the REINFORCE surrogate; the same holds for any loss of the
policy's outputs, TorchRL's ``ClipPPOLoss``, ``A2CLoss``, ``SACLoss`` and ``TD3Loss`` included.

- ``FunctionalGradient`` (a tensorclass [N]) is what ``FunctionalOptimizer.step`` reads: the
  centres and coefficients of g, and the per-sample fields that some directions and step rules
  need (``FIELDS``; a strategy declares which, ``needs``, and is refused when the gradient's
  producer does not ``provide`` them).
- ``FunctionCapture`` is a context manager: inside it, every grad-enabled evaluation of a kernel
  policy's f returns f(y) as a leaf that requires grad and is recorded with its points; after
  ``backward()``, ``gradient()`` is the functional gradient of ``-loss`` (the direction that
  decreases what was backpropagated, which ``FunctionalOptimizer.step`` ascends). Evaluations
  under ``torch.no_grad()`` (a target network's, a collector's) are not recorded, and outside a
  capture f is evaluated without a graph, as before.

Example (any TorchRL loss on a ``make_kernel_actor`` actor)::

    with FunctionCapture(policy_of(actor).function) as capture:
        losses = sac_loss(batch)
        (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
    optimizer.step(capture.gradient())   # f moves; the critics' own optimizer steps the rest
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterable
from dataclasses import dataclass
from typing import cast

import torch
from tensordict import TensorClass
from torch import Tensor, nn

__all__ = ["FIELDS", "FunctionCapture", "FunctionalGradient", "Record", "record", "require"]

#: the optional per-sample fields of a ``FunctionalGradient``, and what each is for
FIELDS: dict[str, str] = {
    "outputs": "f(y_t) plus any parametric part, the head's input [N, A] (the Fisher weights, "
    "the KL of a step)",
    "f_values": "f(y_t) alone [N, A] (what the shrinkage of a step scales; default: outputs)",
    "scale": "each sample's share of the Fisher average [N] (1/n)",
    "action": "the action taken at y_t [N, ...] (a KL step's line search on the surrogate)",
    "weight": "the surrogate's sample weight [N] (a KL step's line search on the surrogate)",
}


class FunctionalGradient(TensorClass):
    """g = sum_t coefficients[t] . k(centres[t], .), the ascent direction of an objective.

    Attributes:
        centres: [N, d] the points y_t (normalised observations: f's inputs).
        coefficients: [N, A] dJ / d f(y_t) of the objective J that a step increases.
        outputs, f_values, scale, action, weight: optional per-sample fields (``FIELDS``);
            None where the producer does not know them.
    """

    centres: Tensor
    coefficients: Tensor
    outputs: Tensor | None = None
    f_values: Tensor | None = None
    scale: Tensor | None = None
    action: Tensor | None = None
    weight: Tensor | None = None

    def provided(self) -> frozenset[str]:
        """The optional fields this gradient holds."""
        return frozenset(name for name in FIELDS if getattr(self, name) is not None)

    def field(self, name: str) -> Tensor:
        """The field ``name``; ValueError naming it when this gradient has none."""
        value = getattr(self, name)
        if value is None:
            raise ValueError(
                f"the functional gradient has no {name!r} ({FIELDS[name]}): its producer "
                f"provides {sorted(self.provided()) or 'none of the optional fields'}"
            )
        return value

    def scaled(self, factor: float) -> FunctionalGradient:
        """The gradient of ``factor`` times the objective (coefficients, weights and Fisher
        shares scaled; points, values and actions kept)."""
        out = self.clone(recurse=False)
        out.coefficients = self.coefficients * factor
        for name in ("scale", "weight"):
            value = getattr(self, name)
            if value is not None:
                setattr(out, name, value * factor)
        return out

    @classmethod
    def average(cls, gradients: list[FunctionalGradient]) -> FunctionalGradient:
        """The gradient of the mean of the objectives: the sum of kernels of each, scaled by
        1 / len (the gradients must hold the same fields)."""
        if not gradients:
            raise ValueError("the mean of no functional gradients")
        joined = cast(FunctionalGradient, torch.cat(cast(list[Tensor], list(gradients))))
        return joined.scaled(1.0 / len(gradients))


def require(needs: Iterable[str], provides: Iterable[str], who: str, producer: str) -> None:
    """ValueError naming ``who`` and ``producer`` when ``who`` needs a field ``producer`` does not
    provide (checked when a run is built, before any step)."""
    missing = sorted(set(needs) - set(provides))
    if missing:
        raise ValueError(
            f"{who} needs the functional gradient's {', '.join(missing)} "
            f"({'; '.join(FIELDS[m] for m in missing)}), which {producer} does not provide "
            f"(it provides {sorted(provides) or 'centres and coefficients only'})"
        )


@dataclass
class Record:
    """One grad-enabled evaluation of f: the points z [N, d] (detached), the leaf f(z) [N, A]
    and the head's input f(z) + any parametric part [N, A] (detached)."""

    points: Tensor
    leaf: Tensor
    outputs: Tensor


_OPEN: contextvars.ContextVar[tuple[FunctionCapture, ...]] = contextvars.ContextVar(
    "kernel_rl_function_captures", default=()
)


class FunctionCapture:
    """Record the evaluations of kernel functions as autograd leaves (see the module docstring).

    Args:
        functions: the ``RKHSFunction`` modules to record (their storage identifies them, so a
            TorchRL loss's functional copy of the policy counts as the policy itself, and its
            target copy does not); none: every function evaluated.

    Captures nest: an evaluation is recorded by every open capture that watches its function,
    all sharing one leaf.
    """

    def __init__(self, *functions: nn.Module):
        self._watched = [self._identity(f) for f in functions]
        self.records: list[Record] = []
        self._token: contextvars.Token | None = None

    @staticmethod
    def _identity(function: nn.Module) -> int:
        coefficients = getattr(function, "coefficients", None)
        if not isinstance(coefficients, Tensor):
            raise TypeError(
                f"FunctionCapture watches RKHSFunction modules, got {type(function).__name__}"
            )
        return coefficients.untyped_storage().data_ptr()

    def watches(self, function: nn.Module) -> bool:
        return not self._watched or self._identity(function) in self._watched

    def __enter__(self) -> FunctionCapture:
        if self._token is not None:
            raise RuntimeError("this FunctionCapture is already open")
        self._token = _OPEN.set((*_OPEN.get(), self))
        return self

    def __exit__(self, *exc) -> None:
        assert self._token is not None
        _OPEN.reset(self._token)
        self._token = None

    def gradient(self, scale: Tensor | None = None) -> FunctionalGradient:
        """The functional gradient of minus what was backpropagated through the recorded leaves
        (a leaf no loss reached contributes zeros), as rows [N] over every call's batch
        dimensions: centres = the points of every record,
        coefficients = -leaf.grad, ``outputs`` and ``f_values`` the values there, ``scale`` (the
        Fisher shares) 1/N unless given [N]."""
        if not self.records:
            raise RuntimeError(
                "the capture recorded no evaluation of a watched kernel function with grad "
                "enabled: evaluate the policy inside the capture, outside torch.no_grad()"
            )
        d, a = self.records[0].points.shape[-1], self.records[0].leaf.shape[-1]

        def rows(tensors: list[Tensor], width: int) -> Tensor:  # every call's points as rows
            return torch.cat([t.reshape(-1, width) for t in tensors])

        points = rows([r.points for r in self.records], d)
        grads = [
            torch.zeros_like(r.leaf) if r.leaf.grad is None else r.leaf.grad for r in self.records
        ]
        n = points.shape[0]
        if scale is None:
            scale = torch.full((n,), 1.0 / n, dtype=torch.float64, device=points.device)
        return FunctionalGradient(
            centres=points,
            coefficients=-rows(grads, a).detach(),
            outputs=rows([r.outputs for r in self.records], a),
            f_values=rows([r.leaf.detach() for r in self.records], a),
            scale=scale,
            batch_size=[n],
        )


def record(
    function: nn.Module, points: Tensor, values: Tensor, parametric: Tensor | None
) -> Tensor:
    """``values`` = f(points), evaluated without a graph, as the policy's forward uses it: a leaf
    that requires grad, recorded by the open captures that watch ``function``, when grad is
    enabled and some do; else ``values`` unchanged."""
    captures = _OPEN.get()
    if not captures or not torch.is_grad_enabled():
        return values
    watching = [c for c in captures if c.watches(function)]
    if not watching:
        return values
    leaf = values.detach().requires_grad_(True)
    outputs = leaf.detach() if parametric is None else (leaf + parametric).detach()
    entry = Record(points.detach(), leaf, outputs)
    for capture in watching:
        capture.records.append(entry)
    return leaf
