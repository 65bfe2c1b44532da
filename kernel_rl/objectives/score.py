"""The score d log mu_f(u | y) / d f(y), by autograd on the function values.

The policy is evaluated inside a ``FunctionCapture`` (``kernel_rl.gradient``): its RKHS part is a
leaf tensor, while the parametric part (if any) and the Gaussian log-std keep their graph. Any
scalar built from the returned log-probabilities then differentiates to (a) the coefficients of
the functional gradient, through the leaf, and (b) ordinary parameter gradients, through the
rest: one code path for the sigmoid, softmax and Gaussian policies.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.modules import ProbabilisticActor

from kernel_rl.gradient import FunctionCapture
from kernel_rl.policy import policy_of


@dataclass
class ScoreTerms:
    """What the objectives need at a set of samples.

    Attributes:
        centres: [N, d] normalised observations y_t (where gradient kernels are centred).
        values: [N, A_f] the leaf f(y_t) (requires grad).
        total: [N, A_f] f(y_t) plus the parametric part, detached: what the head's link reads.
        log_prob: [N] log mu_f(u_t | y_t), differentiable in ``values`` and in parameters.
        entropy: [N] the policy's entropy at y_t (minus log_prob where it has no closed form).
    """

    centres: Tensor
    values: Tensor
    total: Tensor
    log_prob: Tensor
    entropy: Tensor


def score_terms(actor: ProbabilisticActor, observation: Tensor, action: Tensor) -> ScoreTerms:
    """Log-probabilities of ``action`` [N, ...] at ``observation`` [N, d] with a leaf f(y)."""
    policy = policy_of(actor)
    obs = observation.to(policy.function.centres.dtype)
    td = TensorDict({policy.in_keys[0]: obs}, batch_size=[obs.shape[0]])
    with torch.enable_grad(), FunctionCapture(policy.function) as capture:
        dist = actor.get_dist(td)
        log_prob = dist.log_prob(action)
        try:
            entropy = dist.entropy()
        except NotImplementedError:
            entropy = -log_prob
    (evaluation,) = capture.records
    return ScoreTerms(evaluation.points, evaluation.leaf, evaluation.outputs, log_prob, entropy)


def functional_gradient(objective: Tensor, terms: ScoreTerms, retain_graph: bool = True) -> Tensor:
    """Coefficients [N, A_f] of d objective / d f as a sum of kernels at ``terms.centres``.

    By the reproducing property, d f(y_t) / d f = k(y_t, .), so the chain rule gives
    d objective / d f = sum_t (d objective / d f(y_t)) k(y_t, .).
    """
    (grad,) = torch.autograd.grad(objective, terms.values, retain_graph=retain_graph)
    return grad


class HeadGeometry:
    """The policy head's distribution as a function of the values f(y) alone: log-probabilities,
    the exact KL between two sets of values, and the Fisher information in f.

    With v = f(y) [N, A], ``kl(v_old, v_new)`` is KL(mu_old(. | y) || mu_new(. | y)) per sample
    [N] (for the Gaussian head, of the pre-tanh Normal: a bijection leaves the KL unchanged), and
    ``fisher(v)`` [N, A, A] is its Hessian in v_new at v_old (= E_u[s s^T] with the score
    s = d log mu(u|y) / d f(y)): p(1 - p) for the sigmoid head, diag(p) - p p^T for softmax,
    I / sigma^2 for the Gaussian mean. One autograd path serves the three heads.
    """

    def __init__(self, actor: ProbabilisticActor):
        self.actor, self.policy = actor, policy_of(actor)

    def _params(self, values: Tensor) -> dict[str, Tensor]:
        return dict(zip(self.policy.out_keys, self.policy.link(values), strict=True))

    def log_prob(self, values: Tensor, action: Tensor) -> Tensor:
        """log mu(action | y) [N] for f(y) = values [N, A]."""
        td = TensorDict(self._params(values), batch_size=[values.shape[0]])
        return self.actor.build_dist_from_params(td).log_prob(action)

    def kl(self, old: Tensor, new: Tensor) -> Tensor:
        """KL(mu_old || mu_new) per sample, [N], from log-probabilities (finite even where a
        probability underflows)."""
        p, q = self._params(old), self._params(new)
        if self.policy.head == "gaussian":
            var_ratio = (p["scale"] / q["scale"]) ** 2
            mean_term = ((p["loc"] - q["loc"]) / q["scale"]) ** 2
            return (0.5 * (var_ratio + mean_term - 1 - var_ratio.log())).sum(-1)
        log_p = torch.log_softmax(p["logits"], -1)
        log_q = torch.log_softmax(q["logits"], -1)
        return (log_p.exp() * (log_p - log_q)).sum(-1)

    def fisher(self, values: Tensor) -> Tensor:
        """The Fisher information of mu in f(y), [N, A, A] (the Hessian of the KL)."""
        with torch.enable_grad():
            old = values.detach()
            new = old.clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.kl(old, new).sum(), new, create_graph=True)
            rows = [
                torch.autograd.grad(grad[:, a].sum(), new, retain_graph=True)[0]
                for a in range(values.shape[-1])
            ]
        return torch.stack(rows, dim=1).detach()
