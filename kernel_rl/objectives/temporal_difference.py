"""The base of the off-policy losses: a loss on replay samples fitted to TD(0) targets.

Every off-policy learner (``kernel_rl.run.learners.offpolicy``) draws a replay sample [B] of
transitions (``observation``, ``action``, ``("next", "observation")``, ``("next", "reward")``,
``("next", "terminated")``), calls its loss on it, backpropagates the sum of the loss's
``objectives`` once and then moves its targets softly. ``TDLoss`` is that contract and the TD(0)
target every such loss regresses on,

    y = r + gamma (1 - terminated) V(s'),

with V(s') the loss's own (SAC's soft value, TD3's smoothed target Q, DQN's max_a Q'(s', a)).
"""

from __future__ import annotations

import math

from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule

__all__ = ["TDLoss"]


class TDLoss(LossModule):
    """A loss of a kernel actor on replay samples, with TD(0) targets (see the module docstring).

    Args:
        actor: the kernel actor (a TorchRL ``ProbabilisticActor`` reading ``observation``).
        gamma: the discount of the TD(0) target, in [0, 1].
    """

    #: the losses the step backpropagates (their sum), in this order
    objectives: tuple[str, ...] = ()

    def __init__(self, actor: ProbabilisticActor, gamma: float):
        super().__init__()
        if not 0.0 <= gamma <= 1.0 or math.isnan(gamma):
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        self.actor = actor
        self.gamma = gamma

    def observations(self, observation: Tensor) -> TensorDictBase:
        """The actor's input TensorDict of observations [B, d]."""
        return TensorDict({"observation": observation}, batch_size=observation.shape[:1])

    def td_target(self, sample: TensorDictBase, next_value: Tensor) -> Tensor:
        """y = r + gamma (1 - terminated) V(s') [B] from V(s') [B]."""
        reward = sample["next", "reward"].reshape(-1)
        terminated = sample["next", "terminated"].reshape(-1)
        return reward + self.gamma * (~terminated) * next_value

    def forward(self, sample: TensorDictBase, actor: bool = True) -> TensorDictBase:
        """The losses and figures (scalars) of a replay sample [B]; the actor's only with
        ``actor`` (a learner whose actor steps less often asks for them less often)."""
        raise NotImplementedError

    def copy_buffers_(self) -> None:
        """Copy the actor's buffers into a target actor's (none here)."""

    def update_targets(self, tau: float) -> None:
        """Move the targets towards their sources by ``tau`` (none here)."""
