"""TD3's loss for a kernel actor, on a stacked critic (``kernel_rl.objectives.actor_critic``).

The maths and the output keys of TorchRL's ``TD3Loss``; the twin Q-networks and their targets
run as one batched product per layer. With mu the actor's mode (the tanh-squashed Gaussian's
mean in the action box [low, high]) and mu' its target copy::

    a'          = clip(mu'(s') + clip(eps, -noise_clip, noise_clip), low, high),  eps ~ N(0, policy_noise^2)
    y           = r + gamma (1 - terminated) min_j Q'_j(s', a')
    loss_qvalue = mean_i sum_j (Q_j(s_i, a_i) - y_i)^2
    loss_actor  = -mean_i Q_1(s_i, mu(s_i))       (Q detached; only on the steps that ask for it)

The target actor follows the actor by ``update_targets``: its parameters by
(1 - tau) mu' + tau mu, its RKHS functions f' <- (1 - tau) f' + tau f in H
(``kernel_rl.objectives.targets.soft_update_function_``), its other buffers (the normaliser, the
lengthscales) copied.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.objectives.actor_critic import ActorCriticLoss, QEnsemble
from kernel_rl.objectives.targets import copy_buffers_, soft_update_

__all__ = ["KernelTD3Loss"]


class KernelTD3Loss(ActorCriticLoss):
    """TD3's loss (see the module docstring).

    Args:
        actor: the kernel actor (the Gaussian head; its mode is the deterministic action).
        qvalue: the critic ensemble Q(s, a), one output.
        gamma: the discount.
        low, high: the action box's bounds [A] (the target action's clip).
        policy_noise, noise_clip: the target policy smoothing's, in the action's units.
    """

    def __init__(
        self,
        actor: ProbabilisticActor,
        qvalue: QEnsemble,
        *,
        gamma: float,
        low: torch.Tensor,
        high: torch.Tensor,
        policy_noise: float,
        noise_clip: float,
    ):
        super().__init__(actor, qvalue, gamma)
        self.target_actor = copy.deepcopy(actor)
        self.target_actor.requires_grad_(False)
        weight = next(qvalue.parameters())  # the bounds in the critics' device and dtype
        self.register_buffer("low", low.detach().to(weight).clone())
        self.register_buffer("high", high.detach().to(weight).clone())
        self.policy_noise, self.noise_clip = float(policy_noise), float(noise_clip)

    def mode(self, actor: ProbabilisticActor, observation: torch.Tensor) -> torch.Tensor:
        """The actor's deterministic action [B, A] at the observations [B, d]."""
        return actor.get_dist(self.observations(observation)).deterministic_sample

    def forward(self, sample: TensorDictBase, actor: bool = True) -> TensorDictBase:
        """``loss_qvalue`` of a replay sample [B], and ``loss_actor`` with ``actor``."""
        s, a = sample["observation"], sample["action"]
        noise = (torch.randn_like(a) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        with torch.no_grad():
            next_action = self.mode(self.target_actor, sample["next", "observation"]) + noise
            next_action = next_action.clamp(self.low, self.high)
            q_next = self.q(sample["next", "observation"], next_action, target=True)
            y = self.td_target(sample, q_next.squeeze(-1).min(0).values)
        out = {"loss_qvalue": self.critic_loss(self.q(s, a).squeeze(-1), y)}
        if actor:
            q_1 = self.q(s, self.mode(self.actor, s), detached=True, networks=1)
            out["loss_actor"] = -q_1[0].mean()
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def update_targets(self, tau: float) -> None:
        super().update_targets(tau)
        soft_update_(self.target_actor, self.actor, tau)

    def copy_buffers_(self) -> None:
        copy_buffers_(self.target_actor, self.actor)
