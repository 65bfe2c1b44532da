"""How an off-policy learner moves the kernel actor's f on its landmarks (``actor_update``).

The learner captures the functional gradient g = sum_i g_i k(s_i, .) of its actor objective
(of -L) and hands it to its ``ActorUpdate``, one registered option per way of following it:

- ``adam`` (``AdamOnCoefficients``): Adam on f's coefficients a over the current landmarks c_b,
  whose gradient is g's Euclidean coordinates dL/da = -Phi^T g with Phi_ib = k(s_i, c_b) (a
  per-coefficient preconditioner), at ``algorithm.actor_lr``;
- ``functional`` (``FunctionalStep``): the ``FunctionalOptimizer``'s step, built only here, so
  that ``algorithm.direction``, ``algorithm.step`` and ``algorithm.regularization`` are read
  only where they act (by default g projected in H onto the landmarks, its length capped by
  the KL of the Gaussian mean in closed form);
- ``none`` (``HeldAtZero``): f stays at zero, so that the parametric part beside it (required)
  is the whole actor (the linear-only ablation of ``policy=kernel_linear``).

Each is built from the run config, the actor and the learner's generator; ``restart`` is
called when the landmarks change (a refresh re-projects f onto new ones), ``step`` once per
gradient step that moves the actor, and its state is part of the learner's checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from omegaconf import DictConfig
from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.gradient import FunctionalGradient
from kernel_rl.optim import FunctionalOptimizer
from kernel_rl.policy import policy_of
from kernel_rl.registry import Registry
from kernel_rl.rkhs.design import Design
from kernel_rl.run.builders import make_optimizer
from kernel_rl.run.learners.base import build_strategies, load_optimizer

__all__ = ["ACTOR_UPDATES", "ActorUpdate", "AdamOnCoefficients", "FunctionalStep", "HeldAtZero"]

ACTOR_UPDATES: Registry[ActorUpdate] = Registry("algorithm.actor_update", package=__package__)

#: the fields of the off-policy learners' captured gradients (a ``FunctionalStep``'s direction
#: and step rule may need no other)
CAPTURED = frozenset({"outputs", "f_values", "scale"})


class ActorUpdate:
    """One way of moving f along a captured functional gradient (see the module docstring).

    Args:
        cfg: the validated run config.
        actor: the kernel actor whose f moves.
        generator: the learner's generator (an update that draws takes its numbers from it).
    """

    name: ClassVar[str]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            ACTOR_UPDATES.add(cls)

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, generator: torch.Generator):
        self.cfg = cfg
        self.function = policy_of(actor).function

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape, producer: str) -> None:
        """ValueError naming the keys of a config this update cannot honour (``producer``: what
        captures the learner's gradients, for the message); the base refuses nothing."""

    def restart(self) -> None:
        """f's landmarks changed (f was re-projected onto new ones)."""

    def step(self, gradient: FunctionalGradient) -> dict[str, Any]:
        """Move f along ``gradient`` (of -L); returns the step's figures."""
        raise NotImplementedError

    def optimizers(self) -> list[tuple[str, list[Tensor], torch.optim.Optimizer]]:
        """(name, parameters, optimizer) of each torch optimizer it keeps (the learner checks
        their states are finite)."""
        return []

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore ``state_dict``'s output (called after f and its landmarks are loaded)."""


class AdamOnCoefficients(ActorUpdate):
    """Adam on f's live coefficients at ``algorithm.actor_lr``; a fresh state at each restart
    (the coordinates changed with the landmarks)."""

    name = "adam"

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, generator: torch.Generator):
        super().__init__(cfg, actor, generator)
        self.coefficients: nn.Parameter | None = None
        self.optimizer: torch.optim.Optimizer | None = None

    def restart(self) -> None:
        self.coefficients = nn.Parameter(self.function.active_coefficients.detach().clone())
        self.optimizer = torch.optim.Adam(
            [self.coefficients], lr=self.cfg.algorithm.actor_lr, fused=True
        )

    def step(self, gradient: FunctionalGradient) -> dict[str, Any]:
        f = self.function
        assert self.coefficients is not None and self.optimizer is not None
        phi = f.kernel.gram(gradient.centres.to(f.centres.dtype), f.active_centres)  # [N, B]
        self.optimizer.zero_grad()
        self.coefficients.grad = -(phi.T @ gradient.coefficients.to(phi.dtype)).to(
            self.coefficients.dtype
        )  # dL/da = -Phi^T g
        self.optimizer.step()
        with torch.no_grad():
            f.coefficients[: f.num_kernels] = self.coefficients.to(f.coefficients.dtype)
        return {}

    def optimizers(self) -> list[tuple[str, list[Tensor], torch.optim.Optimizer]]:
        if self.optimizer is None:
            return []
        assert self.coefficients is not None
        return [("coefficients", [self.coefficients], self.optimizer)]

    def state_dict(self) -> dict[str, Any]:
        if self.optimizer is None:
            return {"coefficients": None}
        assert self.coefficients is not None
        return {"coefficients": {"value": self.coefficients.detach().clone(),
                                 "optimizer": self.optimizer.state_dict()}}  # fmt: skip

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        saved = state["coefficients"]
        if saved is None:
            return
        self.restart()
        assert self.coefficients is not None and self.optimizer is not None
        with torch.no_grad():
            self.coefficients.copy_(saved["value"])
        load_optimizer(self.optimizer, saved["optimizer"])


class FunctionalStep(ActorUpdate):
    """The ``FunctionalOptimizer``'s step on the landmarks (``algorithm.direction``,
    ``algorithm.step``, ``algorithm.regularization``), its generator the learner's."""

    name = "functional"

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, generator: torch.Generator):
        super().__init__(cfg, actor, generator)
        self.optimizer: FunctionalOptimizer = make_optimizer(cfg, actor, generator)

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape, producer: str) -> None:
        """The direction and the step rule build and need no field the capture lacks."""
        build_strategies(cfg, CAPTURED, producer)

    def step(self, gradient: FunctionalGradient) -> dict[str, Any]:
        f = self.function
        design = Design(f.kernel, gradient.centres.to(f.centres.dtype), f.active_centres)
        stats = self.optimizer.step(gradient, design)
        return {"eta": stats["eta"], "kl": stats.get("kl", math.nan)}

    def state_dict(self) -> dict[str, Any]:
        return {"functional": self.optimizer.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.optimizer.load_state_dict(state["functional"])


class HeldAtZero(ActorUpdate):
    """f stays at zero: the parametric part beside it is the whole actor (refused without
    one)."""

    name = "none"

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape, producer: str) -> None:
        if cfg.policy.parametric_hidden is None:
            raise ValueError(
                "algorithm.actor_update=none holds f at zero: with no parametric part "
                "(policy.parametric_hidden=null) only the log-std would learn; use "
                "policy=kernel_linear (or set policy.parametric_hidden)"
            )

    def step(self, gradient: FunctionalGradient) -> dict[str, Any]:
        return {}
