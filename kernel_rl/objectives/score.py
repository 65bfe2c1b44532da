"""The score d log mu_f(u | y) / d f(y), by autograd on the function values.

The policy's RKHS part is evaluated without grad and turned into a leaf tensor; the parametric
part (if any) and the Gaussian log-std keep their graph. Any scalar built from the returned
log-probabilities then differentiates to (a) the coefficients of the functional gradient, through
the leaf, and (b) ordinary parameter gradients, through the rest: one code path for the sigmoid,
softmax and Gaussian policies.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import policy_of


@dataclass
class ScoreTerms:
    """What the objectives need at a set of samples.

    Attributes:
        centres: [N, d] normalised observations y_t (where gradient kernels are centred).
        values: [N, A_f] the leaf f(y_t) (requires grad).
        log_prob: [N] log mu_f(u_t | y_t), differentiable in ``values`` and in parameters.
        entropy: [N] the policy's entropy at y_t (minus log_prob where it has no closed form).
    """

    centres: Tensor
    values: Tensor
    log_prob: Tensor
    entropy: Tensor


def score_terms(actor: ProbabilisticActor, observation: Tensor, action: Tensor) -> ScoreTerms:
    """Log-probabilities of ``action`` [N, ...] at ``observation`` [N, d] with a leaf f(y)."""
    policy = policy_of(actor)
    z = policy.features(observation.to(policy.function.centres.dtype))
    fz, parametric = policy.values(z)
    leaf = fz.detach().requires_grad_(True)
    total = leaf if parametric is None else leaf + parametric
    params = dict(zip(policy.out_keys, policy.link(total), strict=True))
    dist = actor.build_dist_from_params(TensorDict(params, batch_size=[z.shape[0]]))
    log_prob = dist.log_prob(action)
    try:
        entropy = dist.entropy()
    except NotImplementedError:
        entropy = -log_prob
    return ScoreTerms(z.detach(), leaf, log_prob, entropy)


def functional_gradient(objective: Tensor, terms: ScoreTerms, retain_graph: bool = True) -> Tensor:
    """Coefficients [N, A_f] of d objective / d f as a sum of kernels at ``terms.centres``.

    By the reproducing property, d f(y_t) / d f = k(y_t, .), so the chain rule gives
    d objective / d f = sum_t (d objective / d f(y_t)) k(y_t, .).
    """
    (grad,) = torch.autograd.grad(objective, terms.values, retain_graph=retain_graph)
    return grad
