"""The critic side of the off-policy actor-critics: an ensemble of Q-networks evaluated in one
batched product per layer, its target copy, and the loss base that fits it.

TorchRL's ``SACLoss`` and ``TD3Loss`` evaluate their twin Q-networks through ``torch.vmap`` over
TensorDict parameters, a few dozen small calls and copies per evaluation; on a CPU that
bookkeeping costs more than the networks' matrix products (``benchmarks/step_profile.py``). Here
the n networks' weights are stacked, [n, in, out] per layer, so that all of them run as one
``baddbmm`` per layer on one input batch:

    h_0 = x (broadcast to [n, B, in]),   h_l = relu(b_l + h_(l-1) W_l),   Q = b_L + h_(L-1) W_L

Each network is initialised as ``torch.nn.Linear`` initialises its layers (TorchRL's ``MLP``).
``ActorCriticLoss`` holds the ensemble, its target (moved by ``update_targets``: Q' <- (1 - tau) Q'
+ tau Q) and the critic's regression

    loss_qvalue = mean_i sum_j (Q_j(s_i, a_i) - y_i)^2

to targets y that a subclass computes (``kernel_rl.objectives.sac``, ``kernel_rl.objectives.td3``),
with TorchRL's losses' maths and output keys, on ``TDLoss``'s TD(0) target
y = r + gamma (1 - terminated) V(s').
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor

from kernel_rl.compiled import Compiled
from kernel_rl.objectives.temporal_difference import TDLoss

__all__ = ["ActorCriticLoss", "QEnsemble"]


class QEnsemble(nn.Module):
    """n MLPs of one shape (``in_features`` -> ``hidden`` ReLU layers -> ``out_features``) as
    stacked weights ``weight_l`` [n, in_l, out_l] and ``bias_l`` [n, 1, out_l].

    ``forward(x)``: x [B, in] (every network on the same inputs) or [n, B, in] -> [n, B, out].
    """

    def __init__(
        self,
        n: int,
        in_features: int,
        out_features: int,
        hidden: Sequence[int],
        device: torch.device | str | None = None,
    ):
        super().__init__()
        if n < 1 or in_features < 1 or out_features < 1 or any(h < 1 for h in hidden):
            raise ValueError(
                f"QEnsemble needs n, in_features, out_features and hidden widths >= 1, got n={n}, "
                f"in_features={in_features}, out_features={out_features}, hidden={list(hidden)}"
            )
        self.n = n
        widths = [in_features, *hidden, out_features]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
            layers = [nn.Linear(fan_in, fan_out) for _ in range(n)]  # torch's initialisation
            self.weights.append(nn.Parameter(torch.stack([m.weight.detach().T for m in layers])))
            self.biases.append(nn.Parameter(torch.stack([m.bias.detach()[None] for m in layers])))
        self.to(device)

    def forward(self, x: Tensor, params: Sequence[Tensor] | None = None) -> Tensor:
        """Q of every network at x [B, in] or [n, B, in] -> [n, B, out]; ``params`` (the
        ``parameters()`` order: weights, then biases; [m, ...] each, m <= n: the first m
        networks) in place of the module's own, e.g. detached ones."""
        depth = len(self.weights)
        weights, biases = (
            (list(self.weights), list(self.biases)) if params is None
            else (list(params[:depth]), list(params[depth:]))
        )  # fmt: skip
        h = x.expand(weights[0].shape[0], *x.shape[-2:])
        for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if layer < depth - 1:
                h = h.relu_()  # in place: its backward reads the output
        return h

    def frozen_copy(self) -> QEnsemble:
        """A copy whose parameters take no gradient (a target network)."""
        target = copy.deepcopy(self)
        target.requires_grad_(False)
        return target


class ActorCriticLoss(TDLoss):
    """The shared part of ``KernelSACLoss`` and ``KernelTD3Loss``: the actor, the critic
    ``qvalue`` (a ``QEnsemble``), its target copy, and the critic's regression (the TD(0)
    target is ``TDLoss``'s).

    Args:
        actor: the kernel actor (a TorchRL ``ProbabilisticActor`` reading ``observation``).
        qvalue: the critic ensemble: Q(s, a) of ``observation`` and ``action`` concatenated, one
            output, or Q(s, .) of ``observation``, one output per action (``q`` without an
            action).
        gamma: the discount of the TD(0) target.

    The loss reads the transition keys ``observation``, ``action``, ``("next", "observation")``,
    ``("next", "reward")`` and ``("next", "terminated")`` of a replay sample [B].
    """

    objectives: tuple[str, ...] = ("loss_actor", "loss_qvalue")

    def __init__(self, actor: ProbabilisticActor, qvalue: QEnsemble, gamma: float):
        super().__init__(actor, gamma)
        self.qvalue = qvalue
        self.target_qvalue = qvalue.frozen_copy()

    def q(self, observation: Tensor, action: Tensor | None = None, *, target: bool = False,
          detached: bool = False, networks: int | None = None) -> Tensor:  # fmt: skip
        """The networks' Q at the batch [B] -> [n, B, out] (the target ensemble's with
        ``target``; the online one's parameters detached with ``detached``, for the actor's
        objective; the first ``networks`` of them only, if given)."""
        net = self.target_qvalue if target else self.qvalue
        x = observation if action is None else torch.cat([observation, action], -1)
        if not detached and networks is None:
            return net(x)
        params = [p.detach() if detached else p for p in net.parameters()]
        return net(x, [p[:networks] for p in params])

    def compile_critics(self, **options) -> None:
        """Evaluate the critic ensemble and its target through ``torch.compile`` (``options``
        its keywords), each falling back to eager with a warning where compilation is
        unavailable (``kernel_rl.compiled.Compiled``); the arithmetic is the same up to the
        compiled kernels' rounding."""
        for net in (self.qvalue, self.target_qvalue):
            net.forward = Compiled(net.forward, "the critic ensemble", **options)  # type: ignore[method-assign]

    def critic_loss(self, predicted: Tensor, target: Tensor) -> Tensor:
        """mean_i sum_j (Q_j(s_i, a_i) - y_i)^2 of predictions [n, B] and targets [B]."""
        return (predicted - target).square().sum(0).mean()

    @torch.no_grad()
    def update_targets(self, tau: float) -> None:
        """Q' <- (1 - tau) Q' + tau Q, parameter by parameter (a subclass adds its target
        actor's)."""
        for target, source in zip(
            self.target_qvalue.parameters(), self.qvalue.parameters(), strict=True
        ):
            target.lerp_(source, tau)
