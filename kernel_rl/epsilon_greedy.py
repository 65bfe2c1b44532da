"""Epsilon-greedy exploration around a kernel Q-function (``algorithm=dqn``).

The actor's softmax logits are Q(s, .) (``kernel_rl.objectives.dqn``). Put after the actor in
the collector's policy (``TensorDictSequential(actor, EpsilonGreedy(actor))``), it overwrites the
sampled action with

    a = argmax_a Q(s, a)   with probability 1 - eps,   uniform over the n actions otherwise,

and its log-probability log((1 - eps) [a = argmax] + eps / n); under deterministic interaction
(evaluation, ``predict``) it passes the actor's mode, the greedy action, through. ``eps`` is a
buffer the learner sets (``set_eps``) from its schedule; the draws come from torch's global
generator, as the actor's own sampling does (the run loop seeds it at every iteration, so a
resumed run draws what the uninterrupted one did).
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, interaction_type
from torch import Tensor
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import policy_of

__all__ = ["EpsilonGreedy"]


class EpsilonGreedy(TensorDictModuleBase):
    """Re-samples a kernel actor's ``action`` and ``action_log_prob`` epsilon-greedily on its
    ``logits`` (see the module docstring).

    Args:
        actor: the kernel actor with the softmax head.
        eps: the first probability of a uniform action, in [0, 1].
    """

    eps: Tensor

    def __init__(self, actor: ProbabilisticActor, eps: float = 1.0):
        super().__init__()
        policy = policy_of(actor)
        if policy.head != "softmax":
            raise ValueError(f"epsilon-greedy acts on the softmax head's logits, got {policy.head}")
        distribution = actor.module[-1]
        self.action_key = cast(str, distribution.out_keys[0])
        self.log_prob_key = cast(str, actor.log_prob_key)
        self.in_keys = ["logits"]
        self.out_keys = [self.action_key, self.log_prob_key]
        self.register_buffer("eps", torch.zeros((), device=policy.function.centres.device))
        self.set_eps(eps)

    @torch.no_grad()
    def set_eps(self, eps: float) -> None:
        """The probability of a uniform action from the next step on, in [0, 1]."""
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"eps must lie in [0, 1], got {eps!r}")
        self.eps.fill_(float(eps))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if interaction_type() not in (None, ExplorationType.RANDOM):
            return tensordict  # evaluation: the actor's mode, the greedy action, stands
        logits = tensordict.get("logits")
        n = logits.shape[-1]
        greedy = logits.argmax(-1)
        uniform = torch.randint(n, greedy.shape, device=logits.device)
        explore = torch.rand(greedy.shape, device=logits.device) < self.eps
        index = torch.where(explore, uniform, greedy)
        prob = self.eps / n + (1 - self.eps) * (index == greedy)
        template = tensordict.get(self.action_key)
        action = (
            torch.nn.functional.one_hot(index, n).to(template.dtype)
            if template.shape == logits.shape
            else index.to(template.dtype).reshape(template.shape)
        )
        tensordict.set(self.action_key, action)
        tensordict.set(self.log_prob_key, prob.log().to(logits.dtype))
        return tensordict
