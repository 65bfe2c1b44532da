"""Batch functional REINFORCE (paper §2.1, §2.3, §3, §5) as a torchrl LossModule."""

from __future__ import annotations

from typing import Literal, cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule

from kernel_rl.gradient import FIELDS, FunctionalGradient
from kernel_rl.objectives.advantage import (
    BASELINES,
    CriticAdvantage,
    Keys,
    MeanBaseline,
    ReferenceBaseline,
    ReturnKind,
    Returns,
    read_batch,
)  # fmt: skip
from kernel_rl.objectives.score import functional_gradient, score_terms

__all__ = ["FunctionalReinforceLoss", "IMPORTANCE"]

#: the importance weightings of samples from an older policy (see ``FunctionalReinforceLoss``)
IMPORTANCE = ("none", "plain", "clip", "self_normalized", "per_step")


class FunctionalReinforceLoss(LossModule):
    """The functional policy gradient of a batch of trajectories, as kernel coefficients.

    For n trajectories tau with steps (y_t, u_t, r_t), the estimate of the gradient of
    J(f) = E[r(tau)] in the RKHS H (eq. 1-2, with the reproducing property) is

        g = (1/n) sum_tau rho(tau) sum_t w_t  d log mu_f(u_t | y_t) / d f(y_t)  k(y_t, .)

    where w_t is the batch's ``"advantage"`` (written by the value estimator, see
    ``kernel_rl.objectives.advantage``: returns, minus a mean, reference or critic baseline) and
    rho(tau) = prod_t mu_f(u_t|y_t) / mu_b(u_t|y_t) reweights trajectories collected by an older
    policy mu_b (§5; 1 when ``importance="none"``); with ``importance="per_step"`` each step
    has its own ratio rho_t = mu_f(u_t|y_t) / mu_b(u_t|y_t) instead (PPO's surrogate, unclipped:
    the unbiased gradient of its first-order model, for steps on one batch within a trust
    region). The coefficient beta_t = rho w_t d log mu / d f(y_t) / n comes from autograd on
    the leaf f(y_t), so it serves every distribution (sigmoid: eq. 1; softmax; Gaussian).

    As in torchrl's losses, the advantage is read from the input when present and computed by
    ``value_estimator`` otherwise; ``make_value_estimator`` replaces the estimator (the
    constructor's ``gamma``, ``returns``, ``baseline``, ``advantage``, ``gae_lambda`` and
    ``normalize_advantage`` build the default one). A caller that refits the critic between
    calls reruns ``loss.value_estimator(batch)`` (the training loop does).

    Output: a TensorDict with ``loss_objective`` (minus the surrogate: its backward steps any
    parametric part and the Gaussian log-std), ``loss_critic`` (with a critic: the mean squared
    error to the value target, differentiable for an MLP), ``entropy`` (the mean entropy),
    ``num_trajectories``, ``return_mean`` (mean discounted r(tau)), ``ess`` (effective sample
    size of rho: of the trajectories' weights, or of the steps' with ``per_step``), and two
    sample tables: ``gradient``, a ``kernel_rl.gradient.FunctionalGradient`` [N] with
    ``centres`` [N, d], ``coefficients`` [N, A] and every optional field (``outputs``, the head's
    input f(y_t) + parametric part; ``f_values``; ``action``; ``weight``, the surrogate's sample
    weight rho w_t / n; ``scale``, 1 / n), which ``FunctionalOptimizer`` reads; and ``critic``
    [N] with ``observation`` and ``value_target`` [N, 1]. Its keys are ``tensor_keys``
    (``set_keys`` renames them), ``in_keys`` and ``out_keys``, as in TorchRL's losses.

    Args:
        actor: a ``make_kernel_actor`` actor.
        gamma: discount.
        returns: ``"total"``, ``"discounted_reward_to_go"`` or ``"reward_to_go"``.
        baseline: ``"none"``, ``"mean"``, ``"reference"`` (a reference strategy's return on
            the same exogenous inputs, ``ReferenceBaseline``) or ``"critic"``.
        critic: the value module for ``baseline="critic"``.
        advantage: ``"mc"`` or ``"gae"`` (critic only).
        gae_lambda: GAE's lambda.
        normalize_advantage: standardise w_t - b_t over the batch.
        importance: ``"none"``, ``"plain"``, ``"clip"`` (min(rho, importance_clip)),
            ``"self_normalized"`` (rho / mean rho), or ``"per_step"`` (rho_t per step).
        importance_clip: clip level.
        entropy_coef: weight of an entropy bonus in the surrogate (and so in the gradient).
    """

    _AcceptedKeys = Keys
    default_keys = Keys
    default_value_estimator = "mc"
    tensor_keys: Keys
    out_keys = [
        "loss_objective", "loss_critic", "entropy", "num_trajectories", "return_mean", "ess",
        "gradient", "critic",
    ]  # fmt: skip
    #: the optional ``FunctionalGradient`` fields of its ``gradient``: all of them
    provides = frozenset(FIELDS)

    def __init__(
        self,
        actor: ProbabilisticActor,
        *,
        gamma: float = 0.99,
        returns: ReturnKind = "reward_to_go",
        baseline: Literal["none", "mean", "reference", "critic"] = "mean",
        critic: TensorDictModule | None = None,
        advantage: Literal["mc", "gae"] = "mc",
        gae_lambda: float = 0.95,
        normalize_advantage: bool = False,
        importance: Literal["none", "plain", "clip", "self_normalized", "per_step"] = "none",
        importance_clip: float = 10.0,
        entropy_coef: float = 0.0,
    ):
        if baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
        if (baseline == "critic") != (critic is not None):
            raise ValueError(
                "baseline='critic' needs a critic, and a critic needs baseline='critic'"
            )
        if advantage == "gae" and critic is None:
            raise ValueError("advantage='gae' needs a critic")
        if importance not in IMPORTANCE:
            raise ValueError(f"importance must be one of {IMPORTANCE}, got {importance!r}")
        if not importance_clip > 0:
            raise ValueError(f"importance_clip must be > 0, got {importance_clip}")
        super().__init__()
        self.actor, self.critic = actor, critic
        self.importance, self.importance_clip = importance, float(importance_clip)
        self.entropy_coef = float(entropy_coef)
        self._baseline = baseline
        self.make_value_estimator(
            advantage, gamma=gamma, returns=returns, lmbda=gae_lambda,
            normalize=normalize_advantage,
        )  # fmt: skip

    def make_value_estimator(self, value_type: str | nn.Module | None = None, **hyperparams):
        """Build the advantage estimator: ``value_type`` ``"mc"`` (returns minus the
        constructor's baseline) or ``"gae"`` (critic only), with ``gamma``, ``returns``,
        ``normalize`` and (GAE) ``lmbda``; or an estimator module to use as it is."""
        if isinstance(value_type, nn.Module):
            self._value_estimator = value_type
        elif self.critic is not None:
            kind = cast(Literal["mc", "gae"], value_type or self.default_value_estimator)
            self._value_estimator = CriticAdvantage(self.critic, estimator=kind, **hyperparams)
        else:
            if value_type not in (None, "mc"):
                raise ValueError(f"value_type {value_type!r} needs a critic; use 'mc'")
            hyperparams.pop("lmbda", None)
            cls = {"mean": MeanBaseline, "reference": ReferenceBaseline}.get(
                self._baseline, Returns
            )
            self._value_estimator = cls(**hyperparams)
        self.value_type = value_type
        self._forward_value_estimator_keys()
        return self

    @property
    def in_keys(self) -> list:
        """The batch keys the loss reads (the value estimator's included)."""
        k = self.tensor_keys
        keys = [k.observation, k.action, ("next", k.reward), ("next", k.done),
                ("next", k.terminated), k.mask]  # fmt: skip
        if self.importance != "none":
            keys.append(k.sample_log_prob)
        if self._baseline == "reference":
            keys.append(("next", k.reference_reward))
        return keys

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if isinstance(self._value_estimator, Returns):  # ours share the loss's keys
            self._value_estimator.keys = self.tensor_keys

    # ---------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        with torch.enable_grad():  # the coefficients come from autograd, whatever the caller's mode
            return self._forward(tensordict)

    @torch.no_grad()
    def value_targets(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """(observation [M, d], value_target [M, 1]) of the M valid samples, from a fresh run of
        the value estimator (so with the current critic): what a critic regresses on."""
        self.value_estimator(tensordict)
        k = self.tensor_keys
        obs, target = self._valid(tensordict, k.observation, k.value_target)
        return obs, target.reshape(-1, 1).float()

    def _valid(self, td: TensorDictBase, *keys) -> tuple[Tensor, ...]:
        b = read_batch(td, self.tensor_keys)
        valid = b.mask.reshape(-1).nonzero().squeeze(-1)
        out = []
        for key in keys:
            v = b.td.get(key, None)
            if v is None:
                raise KeyError(f"the loss needs the key {key!r} in its input tensordict")
            out.append(v.reshape(-1, *v.shape[2:])[valid])
        return tuple(out)

    def _forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        if tensordict.get(k.advantage, None) is None:
            self.value_estimator(tensordict)
        b = read_batch(tensordict, k)
        seg, flat_mask = b.segments, b.mask.reshape(-1)
        valid = flat_mask.nonzero().squeeze(-1)
        obs, action, adv, target = self._valid(
            tensordict, k.observation, k.action, k.advantage, k.value_target
        )
        terms = score_terms(self.actor, obs, action)
        traj = seg.traj[valid]
        has_samples = seg.sum(flat_mask.double()) > 0
        n = int(has_samples.sum())
        if n == 0:
            raise ValueError(
                "the batch holds no step that feeds the gradient: no episode ended within its "
                "steps (algorithm.episodes=all uses complete episodes only, unless a critic "
                "bootstraps the tail); raise env.max_steps, or use algorithm.episodes=first or "
                "a critic"
            )

        rho = torch.ones(seg.num_trajectories, dtype=torch.float64, device=obs.device)
        rho_t = rho[traj]  # each step's weight: its trajectory's rho, or its own ratio
        if self.importance != "none":
            (behaviour,) = self._valid(tensordict, k.sample_log_prob)
            delta = terms.log_prob.detach().double() - behaviour.reshape(-1).double()
            if self.importance == "per_step":
                rho_t = delta.exp()
            else:
                log_rho = torch.zeros_like(rho).index_add_(0, traj, delta)
                rho = torch.where(has_samples, self._importance(log_rho, has_samples), 0.0)
                rho_t = rho[traj]
        weights = rho_t if self.importance == "per_step" else rho
        ess = weights.sum() ** 2 / (weights**2).sum().clamp_min(1e-300)

        w = (rho_t * adv.reshape(-1).double()).to(terms.log_prob.dtype)
        surrogate = (w * terms.log_prob).sum() / n + self.entropy_coef * terms.entropy.mean()
        coefficients = functional_gradient(surrogate, terms)
        total = b.td.get(k.returns).reshape(-1)[seg.first]  # G_0 of each trajectory = r(tau)

        out = TensorDict(
            {
                "loss_objective": -surrogate,
                "entropy": terms.entropy.mean().detach(),
                "num_trajectories": torch.tensor(n),
                "return_mean": total[has_samples].mean().float(),
                "ess": ess.float(),
            },
            batch_size=[],
        )
        out["gradient"] = FunctionalGradient(
            centres=terms.centres,
            coefficients=coefficients.detach(),
            outputs=terms.total,
            f_values=terms.values.detach(),
            action=action,
            weight=(w / n).detach(),
            scale=torch.full_like(w, 1.0 / n).detach(),
            batch_size=[valid.numel()],
        )
        out["critic"] = TensorDict(
            {"observation": obs, "value_target": target.reshape(-1, 1).float()},
            batch_size=[valid.numel()],
        )
        if self.critic is not None:
            v = self.critic(TensorDict({k.observation: obs}, [obs.shape[0]]))[k.value]
            out["loss_critic"] = ((v - target.reshape(v.shape).to(v.dtype)) ** 2).mean()
        return out

    def _importance(self, log_rho: Tensor, has_samples: Tensor) -> Tensor:
        """Per-trajectory weights from log rho [n]; the mean runs over ``has_samples``."""
        if self.importance == "self_normalized":
            rho = torch.exp(log_rho - log_rho[has_samples].max())
            return rho / rho[has_samples].mean()
        rho = log_rho.exp()
        return rho.clamp_max(self.importance_clip) if self.importance == "clip" else rho
