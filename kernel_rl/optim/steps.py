"""Step rules: the step length eta along a direction d.

Each rule is a class registered under its ``name`` (``STEP_RULES``) and built by ``_target_``
from ``configs/algorithm/step/<name>.yaml`` with its own arguments. A rule declares what it
needs, and the optimizer computes only that: ``needs_norm`` (||d||_H), ``needs_fisher`` (the
quadratic d^T F d and the exact KL of the batch), ``adapts`` (it reads ``assess``'s verdict).

- ``constant`` eta; ``decay`` eta / (1 + k / decay_steps) ** decay_power;
- ``norm``: eta = delta / ||d||_H (a step of length delta in H); ``norm_decay``: delta decays;
- ``kl``: a trust region, eta such that the batch's mean KL(mu_old || mu_new) = max_kl: the
  closed form eta = sqrt(2 max_kl / mean_t dv_t^T W_t dv_t) of the quadratic model (dv = d(y_t)),
  corrected on the exact KL of the batch by bisection, then halved (at most
  ``line_search_steps`` times; 0: no line search) until the importance-weighted surrogate
  sum_t w_t mu_new(u_t|y_t) / mu_old(u_t|y_t) does not decrease;
- ``kl_decay``: the same step within a radius max_kl / (1 + k / decay_steps) ** decay_power at
  optimizer step k, as ``norm_decay`` shrinks its length: an annealed trust region;
- ``kl_adaptive``: the same step within a radius r that the outcome of the last step adapts, as
  a classical trust-region method does (Nocedal & Wright, Alg. 4.1, with the measured change of
  the return standing in for its ratio of actual to predicted decrease). Before each step the
  optimizer ``assess``es the returns of a fresh batch from the policy the last step made:
  z = (mean_k - mean_{k-1}) / sqrt(se_k^2 + se_{k-1}^2); z > 1 (the step helped, beyond the
  noise) grows r by ``kl_growth``, z < -1 (it hurt) shrinks r by it, else r stays; r starts at
  ``max_kl`` and stays within [max_kl / kl_span, max_kl * kl_span].

With ``reject_worse`` (any rule), a step after which the return fell beyond the noise (z < -1)
is rejected, as a trust-region method rejects a step whose actual decrease is too small: the
training loop restores the policy the step started from and the next batch is drawn from it again.
Only a batch drawn after a step is judged: the batch after a rejection comes from the restored
policy itself, so it is not judged but becomes the reference (a fresh estimate of that policy's
return, not the batch that was kept for passing a test), and the next step is taken from it. That
step is not the rejected one again: each rejection halves the steps (``retreat``: the length of
a step rule, the KL radius of a trust region; at most ``1 / MAX_RETREAT``), as a trust-region
method shrinks its radius after a rejected step, and a step that passes its test restores them
(on a task of ours a rule that retook the same step was rejected every other iteration).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from torch import Tensor

from kernel_rl.registry import Registry

__all__ = [
    "StepRule",
    "ConstantStep",
    "DecayStep",
    "NormStep",
    "NormDecayStep",
    "KLStep",
    "KLDecayStep",
    "AdaptiveKLStep",
    "STEP_RULES",
]

STEP_RULES: Registry[StepRule] = Registry("step rule", package=__package__)

#: the most a run of rejections shrinks the steps: 1/16 of their length (or KL radius)
MAX_RETREAT = 16.0


def is_number(value: Any) -> bool:
    """A real number (an int or a float, not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def _positive(**values: float) -> None:
    for name, value in values.items():
        if not (is_number(value) and value > 0 and math.isfinite(value)):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


#: the largest step size (eta, delta) and KL radius a rule takes: f's coefficients move by eta
#: per unit of direction, and beyond these the policy's values overflow float32 within a step
#: or two (a KL of 100 nats is no trust region)
MAX_STEP, MAX_KL = 1e6, 100.0


def _step_size(high: float, **values: float) -> None:
    _positive(**values)
    for name, value in values.items():
        if value > high:
            raise ValueError(
                f"{name} must be <= {high:g} (larger steps overflow the policy's values), "
                f"got {value!r}"
            )


def _at_least(low: float, **values: float) -> None:
    for name, value in values.items():
        if not (is_number(value) and value >= low and math.isfinite(value)):
            raise ValueError(f"{name} must be a finite number >= {low:g}, got {value!r}")


def decay_factor(iteration: int, decay_steps: float, decay_power: float) -> float:
    """(1 + k / decay_steps) ** -decay_power."""
    return (1 + iteration / decay_steps) ** -decay_power


def decay_args(decay_steps: float, decay_power: float) -> tuple[float, float]:
    """A decay schedule's (decay_steps > 0, decay_power >= 0), checked, as floats."""
    _positive(decay_steps=decay_steps)
    _at_least(0, decay_power=decay_power)
    return float(decay_steps), float(decay_power)


class StepRule:
    """The step length eta along a direction; subclasses give ``initial``.

    Args:
        reject_worse: reject a step after which a fresh batch's return fell beyond its noise.
    """

    name: ClassVar[str]
    needs_norm: ClassVar[bool] = False
    needs_fisher: ClassVar[bool] = False
    adapts: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        STEP_RULES.add(cls)

    def __init__(self, reject_worse: bool = False):
        if not isinstance(reject_worse, bool):
            raise ValueError(f"reject_worse must be true or false, got {reject_worse!r}")
        self.reject_worse = reject_worse
        self.last: tuple[float, float] | None = None  # (mean, standard error) of the reference
        self.pending = False  # a step was taken since the reference: the next batch judges it
        #: the steps' factor after rejections: halved by each, back to 1 when a step passes
        self.retreat = 1.0

    def step_taken(self) -> None:
        """The optimizer took a step: the next ``assess`` judges it."""
        self.pending = True

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        """eta before any line search, at optimizer step ``iteration``, from ||d||_H (when
        ``needs_norm``) and d^T F d (when ``needs_fisher``; else nan)."""
        raise NotImplementedError

    @property
    def needs(self) -> frozenset[str]:
        """The optional ``FunctionalGradient`` fields the rule reads."""
        return frozenset()

    @property
    def assesses(self) -> bool:
        """Whether ``assess`` acts (the rule adapts, or rejects worse steps)."""
        return self.adapts or self.reject_worse

    def adapt(self, z: float) -> None:
        """Move the rule's own state by the last step's verdict z (``adapts`` rules)."""

    def report(self) -> dict[str, float]:
        """Figures of the rule's own state, logged with ``assess``'s verdict."""
        return {}

    def assess(self, returns: Tensor) -> dict[str, float]:
        """Judge the last step by the returns [n] of a fresh batch (one per episode, n >= 2) from
        the policy it made, against those of the last accepted policy's batch:
        z = (mean - mean_ref) / sqrt(se^2 + se_ref^2); an ``adapts`` rule moves by z; with
        ``reject_worse``, z < -1 rejects the step (``rejected`` 1: the caller restores the policy
        it started from, and the reference stays). A batch with no step to judge (the first, or
        the one after a rejection) becomes the reference (z = 0). Returns ``return_z``,
        ``rejected`` and the rule's ``report``; {} when the rule neither adapts nor rejects."""
        if not self.assesses:
            return {}
        returns = returns.detach().double().flatten()
        if returns.numel() < 2 or not bool(returns.isfinite().all()):
            raise ValueError(f"assess needs >= 2 finite returns, got {returns.tolist()[:5]}")
        now = (float(returns.mean()), float(returns.std() / math.sqrt(returns.numel())))
        z = 0.0
        if self.last is not None and self.pending:
            noise = math.hypot(now[1], self.last[1])
            change = now[0] - self.last[0]
            z = change / noise if noise > 0 else 2.0 * ((change > 0) - (change < 0))
            self.adapt(z)
        rejected = self.reject_worse and z < -1
        if rejected:
            self.retreat = max(self.retreat / 2, 1 / MAX_RETREAT)
        elif self.pending:
            self.retreat = 1.0
        self.pending = False
        if not rejected:
            self.last = now
        return {**self.report(), "return_z": z, "rejected": float(rejected),
                "retreat": self.retreat}  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        return {"last": self.last, "pending": self.pending, "retreat": self.retreat}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.last = None if state["last"] is None else tuple(state["last"])
        # files written before ``pending`` existed judged every batch after the first
        self.pending = bool(state.get("pending", self.last is not None))
        self.retreat = float(state.get("retreat", 1.0))  # (absent before the retreat existed)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in vars(self).items() if k not in ("last", "retreat"))
        return f"{type(self).__name__}({args})"


class ConstantStep(StepRule):
    """eta."""

    name = "constant"

    def __init__(self, eta: float = 1.0, reject_worse: bool = False):
        super().__init__(reject_worse)
        _step_size(MAX_STEP, eta=eta)
        self.eta = float(eta)

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        return self.eta


class DecayStep(StepRule):
    """eta / (1 + k / decay_steps) ** decay_power."""

    name = "decay"

    def __init__(
        self,
        eta: float = 1.0,
        decay_steps: float = 10.0,
        decay_power: float = 1.0,
        reject_worse: bool = False,
    ):
        super().__init__(reject_worse)
        _step_size(MAX_STEP, eta=eta)
        self.eta = float(eta)
        self.decay_steps, self.decay_power = decay_args(decay_steps, decay_power)

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        return self.eta * decay_factor(iteration, self.decay_steps, self.decay_power)


class NormStep(StepRule):
    """delta / ||d||_H: a step of length delta in H."""

    name = "norm"
    needs_norm = True

    def __init__(self, delta: float = 1.0, reject_worse: bool = False):
        super().__init__(reject_worse)
        _step_size(MAX_STEP, delta=delta)
        self.delta = float(delta)

    def length(self, iteration: int) -> float:
        return self.delta

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        return self.length(iteration) / norm if norm > 0 else 0.0


class NormDecayStep(NormStep):
    """delta / (1 + k / decay_steps) ** decay_power / ||d||_H."""

    name = "norm_decay"

    def __init__(
        self,
        delta: float = 1.0,
        decay_steps: float = 10.0,
        decay_power: float = 1.0,
        reject_worse: bool = False,
    ):
        super().__init__(delta, reject_worse)
        self.decay_steps, self.decay_power = decay_args(decay_steps, decay_power)

    def length(self, iteration: int) -> float:
        return self.delta * decay_factor(iteration, self.decay_steps, self.decay_power)


class KLStep(StepRule):
    """The trust region: mean KL(mu_old || mu_new) = ``radius`` on the batch (``max_kl``), then
    at most ``line_search_steps`` halvings until the surrogate does not decrease. With
    ``at_basis``, the mean KL at the basis centres is within the radius too: the batch's states
    alone leave f free to change off the data (a grid basis spans the whole box)."""

    name = "kl"
    needs_fisher = True

    def __init__(
        self,
        max_kl: float = 0.1,
        line_search_steps: int = 10,
        reject_worse: bool = False,
        at_basis: bool = False,
    ):
        super().__init__(reject_worse)
        if not isinstance(at_basis, bool):
            raise ValueError(f"at_basis must be true or false, got {at_basis!r}")
        self.at_basis = at_basis
        _step_size(MAX_KL, max_kl=max_kl)
        if isinstance(line_search_steps, bool) or int(line_search_steps) != line_search_steps:
            raise ValueError(f"line_search_steps must be an integer, got {line_search_steps}")
        _at_least(0, line_search_steps=line_search_steps)
        self.max_kl, self.line_search_steps = float(max_kl), int(line_search_steps)
        self.radius = self.max_kl  # the trust region's KL radius

    @property
    def needs(self) -> frozenset[str]:
        """The head's input at the samples (the KL), and for the line search the actions and
        the surrogate's weights."""
        search = {"action", "weight"} if self.line_search_steps > 0 else set()
        return frozenset({"outputs", *search})

    @property
    def region(self) -> float:
        """The KL radius of the next step: ``radius`` after any rejections' retreat."""
        return self.radius * self.retreat

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        return math.sqrt(2 * self.region / fisher_quadratic) if fisher_quadratic > 0 else 0.0

    def report(self) -> dict[str, float]:
        return {"max_kl": self.radius}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "radius": self.radius}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.radius = float(state.get("radius", self.max_kl))


class KLDecayStep(KLStep):
    """The trust region with the radius max_kl / (1 + k / decay_steps) ** decay_power at
    optimizer step k."""

    name = "kl_decay"

    def __init__(
        self,
        max_kl: float = 0.1,
        decay_steps: float = 10.0,
        decay_power: float = 1.0,
        line_search_steps: int = 10,
        reject_worse: bool = False,
        at_basis: bool = False,
    ):
        super().__init__(max_kl, line_search_steps, reject_worse, at_basis)
        self.decay_steps, self.decay_power = decay_args(decay_steps, decay_power)

    def initial(self, iteration: int, norm: float, fisher_quadratic: float) -> float:
        self.radius = self.max_kl * decay_factor(iteration, self.decay_steps, self.decay_power)
        return super().initial(iteration, norm, fisher_quadratic)


class AdaptiveKLStep(KLStep):
    """The trust region with a radius that the last step's verdict grows or shrinks by
    ``kl_growth``, within [max_kl / kl_span, max_kl * kl_span]."""

    name = "kl_adaptive"
    adapts = True

    def __init__(
        self,
        max_kl: float = 0.1,
        kl_growth: float = 2.0,
        kl_span: float = 16.0,
        line_search_steps: int = 10,
        reject_worse: bool = False,
        at_basis: bool = False,
    ):
        super().__init__(max_kl, line_search_steps, reject_worse, at_basis)
        _at_least(1, kl_growth=kl_growth, kl_span=kl_span)
        self.kl_growth, self.kl_span = float(kl_growth), float(kl_span)

    def adapt(self, z: float) -> None:
        if z > 1:
            self.radius = min(self.radius * self.kl_growth, self.max_kl * self.kl_span)
        elif z < -1:
            self.radius = max(self.radius / self.kl_growth, self.max_kl / self.kl_span)
