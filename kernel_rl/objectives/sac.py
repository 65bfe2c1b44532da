"""SAC's loss for a kernel actor, on a stacked critic (``kernel_rl.objectives.actor_critic``).

The maths and the output keys of TorchRL's ``SACLoss`` (version 2: no value network) and, for
discrete actions, ``DiscreteSACLoss``; the twin Q-networks and their targets run as one batched
product per layer. With alpha = exp(log_alpha) (held fixed inside each loss but its own):

Box actions (a = tanh-squashed Gaussian draw, reparametrised; a' likewise at s')::

    y            = r + gamma (1 - terminated) [min_j Q'_j(s', a') - alpha log pi(a' | s')]
    loss_qvalue  = mean_i sum_j (Q_j(s_i, a_i) - y_i)^2
    loss_actor   = mean_i [alpha log pi(a~_i | s_i) - min_j Q_j(s_i, a~_i)]   (Q detached)
    loss_alpha   = mean_i [-log_alpha (log pi(a~_i | s_i) + target_entropy)]  (log pi detached)

Discrete actions (the expectations over the n actions exact; pi the actor's softmax or sigmoid
probabilities)::

    y           = r + gamma (1 - terminated) sum_a pi(a | s') [min_j Q'_j(s', a) - alpha log pi(a | s')]
    loss_actor  = mean_i sum_a pi(a | s_i) [alpha log pi(a | s_i) - min_j Q_j(s_i, a)]
    loss_alpha  = mean_i [-log_alpha (sum_a pi log pi + target_entropy)]

``entropy`` is minus the mean log-probability; ``target_entropy="auto"`` is minus the action
dimension (Box) or 0.98 log n (discrete), as TorchRL's. The actor's objective depends on f only
through f's values at the batch's states, which a ``FunctionCapture`` records.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.modules import ProbabilisticActor
from torchrl.objectives.sac import compute_rsample_log_prob

from kernel_rl.objectives.actor_critic import ActorCriticLoss, QEnsemble

__all__ = ["DISCRETE_ENTROPY_WEIGHT", "KernelSACLoss"]

#: ``target_entropy="auto"`` for n discrete actions: this share of the uniform policy's log n
DISCRETE_ENTROPY_WEIGHT = 0.98


class KernelSACLoss(ActorCriticLoss):
    """SAC's loss (see the module docstring).

    Args:
        actor: the kernel actor: a tanh-squashed Gaussian (Box actions) or a categorical head.
        qvalue: the critic ensemble: Q(s, a) with one output (Box), Q(s, .) with n (discrete).
        gamma: the discount.
        action_dim: the Box's dimension, or None for discrete actions.
        num_actions: the number of discrete actions (None for a Box).
        alpha_init: the temperature's start.
        target_entropy: a number, or ``"auto"``.
    """

    objectives = ("loss_actor", "loss_qvalue", "loss_alpha")

    def __init__(
        self,
        actor: ProbabilisticActor,
        qvalue: QEnsemble,
        *,
        gamma: float,
        action_dim: int | None = None,
        num_actions: int | None = None,
        alpha_init: float = 1.0,
        target_entropy: float | str = "auto",
    ):
        if (action_dim is None) == (num_actions is None):
            raise ValueError("give action_dim (Box actions) or num_actions (discrete), not both")
        super().__init__(actor, qvalue, gamma)
        self.discrete = num_actions is not None
        if target_entropy == "auto":
            target_entropy = (
                DISCRETE_ENTROPY_WEIGHT * math.log(num_actions) if num_actions is not None
                else -float(action_dim)  # type: ignore[arg-type]
            )  # fmt: skip
        device = next(qvalue.parameters()).device
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy), device=device))
        self.log_alpha = torch.nn.Parameter(torch.tensor(math.log(alpha_init), device=device))

    def forward(self, sample: TensorDictBase, actor: bool = True) -> TensorDictBase:
        """The losses and figures (``loss_qvalue``, ``alpha``; with ``actor`` also
        ``loss_actor``, ``loss_alpha``, ``entropy``: scalars) of a replay sample [B]."""
        alpha = self.log_alpha.detach().exp()
        s, s2 = sample["observation"], sample["next", "observation"]
        with torch.no_grad():  # the critic's target, from the current actor at s'
            next_value = self._next_value(s2, alpha)
        y = self.td_target(sample, next_value)
        if self.discrete:
            q = self.q(s)  # [n, B, actions]
            taken = sample["action"].reshape(q.shape[1], -1)
            index = taken.argmax(-1) if taken.shape[-1] == q.shape[-1] else taken[:, 0].long()
            predicted = q.gather(-1, index.expand(q.shape[0], -1)[..., None]).squeeze(-1)
        else:
            predicted = self.q(s, sample["action"]).squeeze(-1)
        out = {"loss_qvalue": self.critic_loss(predicted, y), "alpha": alpha}
        if not actor:
            return TensorDict(out, batch_size=[])
        if self.discrete:
            prob, log_prob = self._probabilities(s)
            inner = alpha * log_prob - q.detach().min(0).values  # the critic's Q(s, .), reused
            loss_actor = (prob * inner).sum(-1).mean()
            log_pi = (prob * log_prob).sum(-1).detach()
        else:
            action, log_prob = compute_rsample_log_prob(self.actor.get_dist(self.observations(s)))
            q_pi = self.q(s, action, detached=True).min(0).values.squeeze(-1)
            loss_actor = (alpha * log_prob - q_pi).mean()
            log_pi = log_prob.detach()
        out.update(
            loss_actor=loss_actor,
            loss_alpha=(-self.log_alpha * (log_pi + self.target_entropy)).mean(),
            entropy=-log_pi.mean(),
        )
        return TensorDict(out, batch_size=[])

    def _next_value(self, s2: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """V(s') [B] under the current actor and the target critics."""
        if self.discrete:
            prob, _ = self._probabilities(s2)
            log_prob = torch.log(torch.where(prob == 0, 1e-8, prob))
            value = self.q(s2, target=True).min(0).values - alpha * log_prob
            return (prob * value).sum(-1)
        action, log_prob = compute_rsample_log_prob(self.actor.get_dist(self.observations(s2)))
        q = self.q(s2, action, target=True).squeeze(-1)  # [n, B]
        return (q - alpha * log_prob).min(0).values

    def _probabilities(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pi(. | s) and its log [B, actions] (the head's probabilities of every action)."""
        dist = self.actor.get_dist(self.observations(s))
        return dist.probs, dist.logits
