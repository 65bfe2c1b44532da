"""Batch functional REINFORCE (paper §2.1, §2.3, §3, §5) as a torchrl LossModule."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import generalized_advantage_estimate

from kernel_rl.objectives.critic import KernelRidgeCritic
from kernel_rl.objectives.returns import Segments, discounted_returns
from kernel_rl.objectives.score import functional_gradient, score_terms

__all__ = ["FunctionalReinforceLoss", "RETURNS"]

RETURNS = ("total", "discounted_reward_to_go", "reward_to_go")


class FunctionalReinforceLoss(LossModule):
    """The functional policy gradient of a batch of trajectories, as kernel coefficients.

    For n trajectories tau with steps (y_t, u_t, r_t), the estimate of the gradient of
    J(f) = E[r(tau)] in the RKHS H (eq. 1-2, with the reproducing property) is

        g = (1/n) sum_tau rho(tau) sum_t w_t  d log mu_f(u_t | y_t) / d f(y_t)  k(y_t, .)

    where w_t is one of (minus a baseline b_t)

    - ``returns="total"``: the total discounted return r(tau) = sum_s gamma^s r_s (eq. 2);
    - ``returns="discounted_reward_to_go"``: gamma^t G_t with G_t = sum_{s>=t} gamma^{s-t} r_s
      (§2.3; t the step within the episode): unbiased for J = E[sum_s gamma^s r_s];
    - ``returns="reward_to_go"``: G_t without the gamma^t, the common form; for gamma < 1 it is
      not the gradient of J (it weights late steps as if each started an episode), but it is
      what actor-critic methods use, and it is exact for gamma = 1;

    and rho(tau) = prod_t mu_f(u_t|y_t) / mu_b(u_t|y_t) reweights
    trajectories collected by an older policy mu_b (§5; 1 when ``importance="none"``). The
    coefficient beta_t = rho w_t d log mu / d f(y_t) / n comes from autograd on the leaf f(y_t),
    so it serves every distribution (sigmoid: eq. 1; softmax; Gaussian).

    Baselines: ``"none"``; ``"mean"`` (the batch mean of r(tau) for total returns, of G_t over
    samples at the same step index for reward-to-go); ``"critic"``: a value module V(y)
    (an MLP ``ValueOperator`` trained by ``loss_critic``, or a ``KernelRidgeCritic`` refitted on
    ``value_target``) with Monte-Carlo (truncations bootstrapped by V) or GAE advantages.

    Output: a TensorDict with ``loss_objective`` (minus the surrogate: its backward steps any
    parametric part and the Gaussian log-std), ``loss_critic``, ``loss_entropy`` (minus the mean
    entropy, for logging), ``entropy``, ``num_trajectories``, ``return_mean`` (mean discounted r(tau)),
    ``ess`` (effective sample size of rho), and two sample tables:
    ``gradient`` [N] with ``centres`` [N, d], ``coefficients`` [N, A], ``values`` [N, A] (the
    head's input f(y_t) + parametric part), ``action``, ``weight`` [N] (the surrogate's sample
    weight rho w_t / n) and ``scale`` [N] (1 / n), which ``FunctionalOptimizer`` reads; and
    ``critic`` [N] with ``observation`` and ``value_target`` [N, 1].

    Args:
        actor: a ``make_kernel_actor`` actor.
        gamma: discount.
        returns: ``"total"``, ``"discounted_reward_to_go"`` or ``"reward_to_go"``.
        baseline: ``"none"``, ``"mean"`` or ``"critic"``.
        critic: the value module for ``baseline="critic"``.
        advantage: ``"mc"`` or ``"gae"`` (critic only).
        gae_lambda: GAE's lambda.
        normalize_advantage: standardise w_t - b_t over the batch.
        importance: ``"none"``, ``"plain"``, ``"clip"`` (min(rho, importance_clip)) or
            ``"self_normalized"`` (rho / mean rho).
        importance_clip: clip level.
        entropy_coef: weight of an entropy bonus in the surrogate (and so in the gradient).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (change them with ``set_keys``).

        Attributes:
            observation: observation y_t. Defaults to ``"observation"``.
            action: action u_t. Defaults to ``"action"``.
            reward: reward, under ``"next"``. Defaults to ``"reward"``.
            done: end of a trajectory, under ``"next"``. Defaults to ``"done"``.
            terminated: true termination, under ``"next"``. Defaults to ``"terminated"``.
            sample_log_prob: behaviour log-probability. Defaults to ``"action_log_prob"``.
            value: critic output. Defaults to ``"state_value"``.
            mask: valid-sample mask of padded collector batches. Defaults to ``("collector", "mask")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        sample_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        mask: NestedKey = ("collector", "mask")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor: ProbabilisticActor,
        *,
        gamma: float = 0.99,
        returns: Literal["total", "discounted_reward_to_go", "reward_to_go"] = "reward_to_go",
        baseline: Literal["none", "mean", "critic"] = "mean",
        critic: TensorDictModule | None = None,
        advantage: Literal["mc", "gae"] = "mc",
        gae_lambda: float = 0.95,
        normalize_advantage: bool = False,
        importance: Literal["none", "plain", "clip", "self_normalized"] = "none",
        importance_clip: float = 10.0,
        entropy_coef: float = 0.0,
    ):
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if returns not in RETURNS:
            raise ValueError(f"returns must be one of {RETURNS}, got {returns!r}")
        if baseline not in ("none", "mean", "critic"):
            raise ValueError(f"baseline must be none, mean or critic, got {baseline!r}")
        if (baseline == "critic") != (critic is not None):
            raise ValueError(
                "baseline='critic' needs a critic, and a critic needs baseline='critic'"
            )
        if baseline == "critic" and returns == "total":
            raise ValueError(
                "a critic baseline estimates the reward-to-go: use returns='reward_to_go' or "
                "'discounted_reward_to_go'"
            )
        if advantage not in ("mc", "gae") or (advantage == "gae" and critic is None):
            raise ValueError(f"advantage must be 'mc', or 'gae' with a critic; got {advantage!r}")
        if not 0 <= gae_lambda <= 1:
            raise ValueError(f"gae_lambda must be in [0, 1], got {gae_lambda}")
        if importance not in ("none", "plain", "clip", "self_normalized"):
            raise ValueError(
                f"importance must be none, plain, clip or self_normalized, got {importance!r}"
            )
        if not importance_clip > 0:
            raise ValueError(f"importance_clip must be > 0, got {importance_clip}")
        super().__init__()
        self.actor, self.critic = actor, critic
        self.gamma, self.returns, self.baseline = float(gamma), returns, baseline
        self.advantage, self.gae_lambda = advantage, float(gae_lambda)
        self.normalize_advantage = bool(normalize_advantage)
        self.importance, self.importance_clip = importance, float(importance_clip)
        self.entropy_coef = float(entropy_coef)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    # ------------------------------------------------------------------ input
    def _get(self, td: TensorDictBase, key: NestedKey, name: str) -> Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"the loss needs the key {key!r} ({name}) in its input tensordict")
        return value

    def _read(self, td: TensorDictBase) -> dict[str, Tensor]:
        k = self.tensor_keys
        if td.batch_dims < 1:
            raise ValueError("the input tensordict needs a time dimension (batch [..., T])")
        td = td.reshape(-1, td.shape[-1]) if td.batch_dims != 2 else td
        shape = td.shape
        out = {"td": td}
        for name, key in (("reward", ("next", k.reward)), ("done", ("next", k.done))):
            v = self._get(td, key, name)
            if v.shape not in (shape, (*shape, 1)):
                raise ValueError(
                    f"{key!r} must have shape {tuple(shape)} or {(*shape, 1)}, got {tuple(v.shape)}"
                )
            out[name] = v.reshape(shape)
        if not torch.isfinite(out["reward"]).all():
            raise ValueError(f"{('next', k.reward)!r} contains NaN or inf")
        term = td.get(("next", k.terminated), None)
        out["terminated"] = out["done"] if term is None else term.reshape(shape)
        out["done"] = out["done"].bool()
        out["terminated"] = out["terminated"].bool()
        obs = self._get(td, k.observation, "observation")
        if obs.shape[:2] != shape:
            raise ValueError(
                f"{k.observation!r} must have shape {tuple(shape)} + [d], got {tuple(obs.shape)}"
            )
        out["observation"] = obs
        out["action"] = self._get(td, k.action, "action")
        mask = td.get(k.mask, None)
        out["mask"] = (
            torch.ones(shape, dtype=torch.bool, device=obs.device)
            if mask is None
            else mask.reshape(shape).bool()
        )
        if self.importance != "none":
            out["behaviour_log_prob"] = self._get(
                td, k.sample_log_prob, "behaviour log-probability"
            ).reshape(shape)
        return out

    # ---------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        with torch.enable_grad():  # the coefficients come from autograd, whatever the caller's mode
            return self._forward(tensordict)

    @torch.no_grad()
    def value_targets(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """(observation [M, d], value_target [M, 1]) of the M valid samples, with the current
        critic: what a critic regresses on (the same targets as ``out["critic"]`` of the forward,
        without the policy's score terms)."""
        x = self._read(tensordict)
        t = self._weights(x)
        valid = t["mask"].reshape(-1).nonzero().squeeze(-1)
        obs = x["observation"].reshape(-1, x["observation"].shape[-1])[valid]
        return obs, t["value_target"][valid].unsqueeze(-1).float()

    def _forward(self, tensordict: TensorDictBase) -> TensorDict:
        x = self._read(tensordict)
        t = self._weights(x)
        mask, seg, weight, value_target = t["mask"], t["seg"], t["weight"], t["value_target"]
        values, total, flat_mask = t["values"], t["total"], mask.reshape(-1)

        # only the valid samples from here on
        valid = flat_mask.nonzero().squeeze(-1)
        obs = x["observation"].reshape(-1, x["observation"].shape[-1])[valid]
        action = x["action"].reshape(-1, *x["action"].shape[2:])[valid]
        terms = score_terms(self.actor, obs, action)
        traj = seg.traj[valid]
        has_samples = seg.sum(flat_mask.double()) > 0
        n = int(has_samples.sum())

        rho = torch.ones(seg.num_trajectories, dtype=torch.float64, device=obs.device)
        if self.importance != "none":
            delta = (
                terms.log_prob.detach().double()
                - x["behaviour_log_prob"].reshape(-1)[valid].double()
            )
            log_rho = torch.zeros_like(rho).index_add_(0, traj, delta)
            rho = torch.where(has_samples, self._importance(log_rho, has_samples), 0.0)
        ess = rho.sum() ** 2 / (rho**2).sum().clamp_min(1e-300)

        w = (rho[traj] * weight[valid]).to(terms.log_prob.dtype)
        surrogate = (w * terms.log_prob).sum() / n + self.entropy_coef * terms.entropy.mean()
        coefficients = functional_gradient(surrogate, terms)

        out = TensorDict(
            {
                "loss_objective": -surrogate,
                "loss_entropy": -terms.entropy.mean().detach(),
                "entropy": terms.entropy.mean().detach(),
                "num_trajectories": torch.tensor(n),
                "return_mean": total[has_samples].mean().float(),
                "ess": ess.float(),
            },
            batch_size=[],
        )
        out["gradient"] = TensorDict(
            {
                "centres": terms.centres,
                "coefficients": coefficients.detach(),
                "values": terms.total,
                "action": action,
                "weight": (w / n).detach(),
                "scale": torch.full_like(w, 1.0 / n).detach(),
            },
            batch_size=[valid.numel()],
        )
        out["critic"] = TensorDict(
            {"observation": obs, "value_target": value_target[valid].unsqueeze(-1).float()},
            batch_size=[valid.numel()],
        )
        if self.critic is not None:
            v = values.reshape(-1)[valid]
            err = (v - value_target[valid].to(v.dtype)) ** 2
            out["loss_critic"] = (
                err.mean()
                if not isinstance(self.critic, KernelRidgeCritic)
                else err.mean().detach()
            )
        return out

    def _weights(self, x: dict[str, Tensor]) -> dict:
        """The per-sample weights w_t (returns minus baseline), value targets and critic values
        of a read batch (flattened [R*T]), before any masking to the valid samples."""
        mask, done = x["mask"], x["done"] | ~x["mask"]
        reward = torch.where(mask, x["reward"], 0.0).double()
        seg = Segments.from_done(done)

        values = next_values = None
        if self.critic is not None:
            obs_key, value_key = self.tensor_keys.observation, self.tensor_keys.value
            nxt = self._get(x["td"], ("next", obs_key), "next observation, for the critic")
            values = self.critic(x["td"].select(obs_key).clone())[value_key]
            with torch.no_grad():
                next_values = self.critic(x["td"].empty().set(obs_key, nxt))[value_key]
            values, next_values = values.reshape(mask.shape), next_values.reshape(mask.shape)

        ends_open = done & ~x["terminated"]
        ends_open[:, -1] |= ~x["done"][:, -1]
        bootstrap = (
            None
            if next_values is None
            else torch.where(ends_open & mask, next_values.double(), 0.0)
        )
        rtg = discounted_returns(reward, done, self.gamma, bootstrap)
        flat_mask = mask.reshape(-1)
        total = rtg.reshape(-1)[seg.first]  # r(tau) = G_0 of each trajectory
        weight = total[seg.traj] if self.returns == "total" else rtg.reshape(-1)
        value_target = rtg.reshape(-1)

        if self.baseline == "mean":
            weight = weight - self._mean_baseline(weight, seg, flat_mask)
        elif self.baseline == "critic":
            if self.advantage == "gae":
                adv, target = generalized_advantage_estimate(
                    self.gamma,
                    self.gae_lambda,
                    values.detach().unsqueeze(-1).double(),
                    next_values.unsqueeze(-1).double(),
                    reward.unsqueeze(-1),
                    done.unsqueeze(-1),
                    x["terminated"].unsqueeze(-1),
                )
                weight, value_target = adv.reshape(-1), target.reshape(-1)
            else:
                weight = weight - values.detach().reshape(-1).double()
        if self.normalize_advantage:
            w = weight[flat_mask]
            weight = (weight - w.mean()) / w.std().clamp_min(1e-8)
        if self.returns == "discounted_reward_to_go":
            weight = weight * self.gamma ** seg.step.double()

        return {
            "mask": mask, "seg": seg, "weight": weight, "value_target": value_target,
            "values": values, "total": total,
        }  # fmt: skip

    # ---------------------------------------------------------------- helpers
    def _mean_baseline(self, weight: Tensor, seg: Segments, mask: Tensor) -> Tensor:
        if self.returns == "total":  # the mean of r(tau) over trajectories
            per_traj = seg.sum(torch.where(mask, weight, 0.0)) / seg.sum(mask.double()).clamp_min(1)
            has = seg.sum(mask.double()) > 0
            return per_traj[has].mean()
        # the mean reward-to-go of the samples at the same step index
        steps = int(seg.step.max()) + 1
        num = torch.zeros(steps, dtype=weight.dtype, device=weight.device).index_add_(
            0, seg.step, torch.where(mask, weight, 0.0)
        )
        cnt = torch.zeros_like(num).index_add_(0, seg.step, mask.to(num.dtype))
        return (num / cnt.clamp_min(1))[seg.step]

    def _importance(self, log_rho: Tensor, has_samples: Tensor) -> Tensor:
        """Per-trajectory weights from log rho [n]; the mean runs over ``has_samples``."""
        if self.importance == "self_normalized":
            rho = torch.exp(log_rho - log_rho[has_samples].max())
            return rho / rho[has_samples].mean()
        rho = log_rho.exp()
        return rho.clamp_max(self.importance_clip) if self.importance == "clip" else rho
