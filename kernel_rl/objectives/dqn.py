"""DQN's loss for a kernel Q-function: Q(s, .) is the kernel actor's f (one output per action,
the softmax head's logits; plus any parametric part), so the RKHS function is the value.

The maths and the output keys of TorchRL's ``DQNLoss`` (with SB3's Huber loss by default), a
target copy Q' of the whole actor (its RKHS function included) following it by
``update_targets``::

    y     = r + gamma (1 - terminated) max_a Q'(s', a)
    loss  = mean_i rho(Q(s_i, a_i) - y_i),   rho the Huber loss (smooth_l1, threshold 1) or x^2 (l2)

or with ``double`` (Double DQN, van Hasselt et al. 2016; TorchRL's ``double_dqn``) the target's
action chosen by the online Q: y = r + gamma (1 - terminated) Q'(s', argmax_a Q(s', a)).

The loss depends on f only through f(s_i) at the batch's states, which a ``FunctionCapture``
records: its functional gradient is sum_i dloss/dQ(s_i, a_i) e_(a_i) k(s_i, .). The target's
functions follow in H (``kernel_rl.objectives.targets.soft_update_``: with tau = 1, as SB3's
DQN, a copy).
"""

from __future__ import annotations

import copy
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.modules import ProbabilisticActor

from kernel_rl.objectives.targets import copy_buffers_, soft_update_
from kernel_rl.objectives.temporal_difference import TDLoss
from kernel_rl.policy import policy_of

__all__ = ["LOSS_FUNCTIONS", "KernelDQNLoss"]

#: the regression's rho: SB3's DQN uses the Huber loss, TorchRL's ``DQNLoss`` l2 by default
LOSS_FUNCTIONS = ("smooth_l1", "l2")


class KernelDQNLoss(TDLoss):
    """DQN's loss (see the module docstring).

    Args:
        actor: the kernel actor with the softmax head: its logits [B, n] are Q(s, .).
        gamma: the discount.
        loss_function: ``smooth_l1`` (Huber) or ``l2``.
        double: Double DQN's target.
    """

    objectives = ("loss",)

    def __init__(
        self,
        actor: ProbabilisticActor,
        *,
        gamma: float,
        loss_function: Literal["smooth_l1", "l2"] = "smooth_l1",
        double: bool = False,
    ):
        super().__init__(actor, gamma)
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(
                f"loss_function must be one of {LOSS_FUNCTIONS}, got {loss_function!r}"
            )
        if policy_of(actor).head != "softmax":
            raise ValueError(
                f"a kernel Q-function is the softmax head's logits, one per action; got the "
                f"{policy_of(actor).head} head"
            )
        self.loss_function, self.double = loss_function, bool(double)
        self.target_actor = copy.deepcopy(actor)
        self.target_actor.requires_grad_(False)

    def values(self, actor: ProbabilisticActor, observation: Tensor) -> Tensor:
        """Q(s, .) [B, n] of ``actor`` (the actor's or its target's) at observations [B, d]."""
        return policy_of(actor)(self.observations(observation))["logits"]

    def forward(self, sample: TensorDictBase, actor: bool = True) -> TensorDictBase:
        """``loss`` and ``q_value`` (the mean Q(s_i, a_i)) of a replay sample [B] (``actor``:
        every step moves the Q-function, which is the actor)."""
        s2 = sample["next", "observation"]
        with torch.no_grad():  # (nothing recorded by a capture: no graph)
            next_q = self.values(self.target_actor, s2)
            if self.double:
                chosen = self.values(self.actor, s2).argmax(-1, keepdim=True)
                next_value = next_q.gather(-1, chosen).squeeze(-1)
            else:
                next_value = next_q.max(-1).values
            y = self.td_target(sample, next_value)
        q = self.values(self.actor, sample["observation"])
        taken = sample["action"].reshape(q.shape[0], -1)
        index = taken.argmax(-1) if taken.shape[-1] == q.shape[-1] else taken[:, 0].long()
        predicted = q.gather(-1, index[:, None]).squeeze(-1)
        if self.loss_function == "smooth_l1":
            loss = torch.nn.functional.smooth_l1_loss(predicted, y)
        else:
            loss = (predicted - y).square().mean()
        return TensorDict({"loss": loss, "q_value": predicted.detach().mean()}, batch_size=[])

    @torch.no_grad()
    def update_targets(self, tau: float) -> None:
        """Q' <- (1 - tau) Q' + tau Q: the parametric part's parameters, the RKHS function in
        H, the other buffers copied."""
        soft_update_(self.target_actor, self.actor, tau)

    def copy_buffers_(self) -> None:
        copy_buffers_(self.target_actor, self.actor)
