"""Advantage estimators: the per-step weights w_t of the functional policy gradient (§2.3, §5).

Each estimator is a TensorDict step, like torchrl's value estimators: it reads a collector batch
[..., T] (time last; ``("next", "reward" | "done" | "terminated")``, and the valid-sample mask
``("collector", "mask")`` when the batch is padded) and writes, each of shape [..., T, 1] and 0
on invalid samples:

- ``"advantage"``: w_t, what ``FunctionalReinforceLoss`` multiplies d log mu / d f(y_t) by;
- ``"value_target"``: what a critic regresses on (G_t, or GAE's lambda-return);
- ``"return"``: G_t = sum_{s>=t} gamma^{s-t} r_s, bootstrapped by the critic where a trajectory
  is cut without terminating.

The family (one class per idea):

- ``Returns``: w_t = r(tau) (``returns="total"``, eq. 2) or G_t (``"reward_to_go"``) or
  gamma^t G_t (``"discounted_reward_to_go"``: unbiased for J = E[sum_s gamma^s r_s]);
- ``MeanBaseline``: the same minus the batch mean (of r(tau) over trajectories, or of G_t over
  the samples at the same step index);
- ``ReferenceBaseline``: an input-driven baseline (Mao et al., 2019): the return G_t^ref that a
  fixed reference strategy earned on the same exogenous inputs (the env's
  ``("next", "reference_reward")``, e.g. buy-and-hold on the same market path), plus the batch
  mean of G_t - G_t^ref. Unbiased when the reference depends only on inputs the actions cannot
  change: then E[d log mu(u_t|y_t) G_t^ref] = 0, since u_t is drawn independently of the
  future inputs;
- ``CriticAdvantage``: G_t - V(y_t) (``estimator="mc"``) or GAE(gamma, lambda)
  (``estimator="gae"``, torchrl's ``generalized_advantage_estimate``), V a critic module.

With ``normalize=True`` w_t is standardised over the valid samples (before the gamma^t factor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives.value.functional import generalized_advantage_estimate

from kernel_rl.objectives.returns import Segments, discounted_returns

__all__ = [
    "BASELINES",
    "RETURNS",
    "Batch",
    "CriticAdvantage",
    "Keys",
    "MeanBaseline",
    "ReferenceBaseline",
    "Returns",
    "read_batch",
]

BASELINES = ("none", "mean", "reference", "critic")
RETURNS = ("total", "discounted_reward_to_go", "reward_to_go")
ReturnKind = Literal["total", "discounted_reward_to_go", "reward_to_go"]


@dataclass
class Keys:
    """Tensordict keys of a collector batch (the loss and the estimators share them)."""

    observation: NestedKey = "observation"
    action: NestedKey = "action"
    reward: NestedKey = "reward"
    done: NestedKey = "done"
    terminated: NestedKey = "terminated"
    sample_log_prob: NestedKey = "action_log_prob"
    value: NestedKey = "state_value"
    mask: NestedKey = ("collector", "mask")
    advantage: NestedKey = "advantage"
    value_target: NestedKey = "value_target"
    returns: NestedKey = "return"
    reference_reward: NestedKey = "reference_reward"


@dataclass
class Batch:
    """A collector batch read as [R, T] rows (time last).

    Attributes:
        td: the batch, reshaped to [R, T].
        reward: [R, T] float64, 0 on invalid samples.
        done: [R, T] bool: a trajectory ends here (or the next sample is invalid).
        terminated: [R, T] bool: a true termination (no bootstrap).
        mask: [R, T] bool valid samples.
        segments: the trajectory structure of ``done``.
    """

    td: TensorDictBase
    reward: Tensor
    done: Tensor
    terminated: Tensor
    mask: Tensor
    segments: Segments

    @property
    def shape(self) -> torch.Size:
        return self.mask.shape


def _get(td: TensorDictBase, key: NestedKey, name: str) -> Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"the key {key!r} ({name}) is missing from the input tensordict")
    return value


def read_batch(td: TensorDictBase, keys: Keys) -> Batch:
    """Validate and read a collector batch [..., T]; raises on missing keys, bad shapes and
    non-finite rewards."""
    if td.batch_dims < 1:
        raise ValueError("the input tensordict needs a time dimension (batch [..., T])")
    td = td.reshape(-1, td.shape[-1]) if td.batch_dims != 2 else td
    shape = td.shape
    read = {}
    for name, key in (("reward", ("next", keys.reward)), ("done", ("next", keys.done))):
        v = _get(td, key, name)
        if v.shape not in (shape, (*shape, 1)):
            raise ValueError(
                f"{key!r} must have shape {tuple(shape)} or {(*shape, 1)}, got {tuple(v.shape)}"
            )
        read[name] = v.reshape(shape)
    if not torch.isfinite(read["reward"]).all():
        raise ValueError(f"{('next', keys.reward)!r} contains NaN or inf")
    term = td.get(("next", keys.terminated), None)
    terminated = (read["done"] if term is None else term.reshape(shape)).bool()
    m = td.get(keys.mask, None)
    mask = (
        torch.ones(shape, dtype=torch.bool, device=td.device)
        if m is None
        else m.reshape(shape).bool()
    )
    done = read["done"].bool() | ~mask
    reward = torch.where(mask, read["reward"], 0.0).double()
    return Batch(td, reward, done, terminated, mask, Segments.from_done(done))


class Returns(nn.Module):
    """w_t = the return of ``returns`` (no baseline); see the module docstring.

    Args:
        gamma: discount in [0, 1].
        returns: ``"total"``, ``"discounted_reward_to_go"`` or ``"reward_to_go"``.
        normalize: standardise w_t over the valid samples.
    """

    def __init__(self, gamma: float = 0.99, returns: ReturnKind = "reward_to_go",
                 normalize: bool = False):  # fmt: skip
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if returns not in RETURNS:
            raise ValueError(f"returns must be one of {RETURNS}, got {returns!r}")
        super().__init__()
        self.gamma, self.returns, self.normalize = float(gamma), returns, bool(normalize)
        self.keys = Keys()

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.keys
        return [("next", k.reward), ("next", k.done), ("next", k.terminated), k.mask]

    @property
    def out_keys(self) -> list[NestedKey]:
        return [self.keys.advantage, self.keys.value_target, self.keys.returns]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``out_keys`` [..., T, 1] into ``tensordict`` and returns it."""
        b = read_batch(tensordict, self.keys)
        g = discounted_returns(b.reward, b.done, self.gamma, self._bootstrap(b))
        seg, flat_mask = b.segments, b.mask.reshape(-1)
        rtg = g.reshape(-1)
        weight = self._weight(seg, rtg)
        weight, value_target = self._advantage(b, weight, rtg)
        if self.normalize:
            w = weight[flat_mask]
            weight = (weight - w.mean()) / w.std().clamp_min(1e-8)
        if self.returns == "discounted_reward_to_go":
            weight = weight * self.gamma ** seg.step.double()
        shape = (*tensordict.shape, 1)
        for key, value in zip(self.out_keys, (weight, value_target, rtg), strict=True):
            tensordict.set(key, torch.where(flat_mask, value, 0.0).reshape(shape))
        return tensordict

    def _weight(self, seg: Segments, rtg: Tensor) -> Tensor:
        """[R*T] the return each step is weighted by: its trajectory's r(tau) (``"total"``, the
        reward-to-go at the trajectory's first step) or its own reward-to-go."""
        return rtg[seg.first][seg.traj] if self.returns == "total" else rtg

    def _bootstrap(self, b: Batch) -> Tensor | None:
        """[R, T] values added (times gamma) where a trajectory is cut without terminating."""
        return None

    def _advantage(self, b: Batch, weight: Tensor, rtg: Tensor) -> tuple[Tensor, Tensor]:
        """(w_t, value target) [R*T] from the returns ``weight`` and the reward-to-go ``rtg``."""
        return weight, rtg


class MeanBaseline(Returns):
    """Returns minus their batch mean: of r(tau) over trajectories (``returns="total"``), of G_t
    over the valid samples at the same step index otherwise."""

    def _advantage(self, b: Batch, weight: Tensor, rtg: Tensor) -> tuple[Tensor, Tensor]:
        seg, mask = b.segments, b.mask.reshape(-1)
        if self.returns == "total":
            count = seg.sum(mask.double())
            per_traj = seg.sum(torch.where(mask, weight, 0.0)) / count.clamp_min(1)
            return weight - per_traj[count > 0].mean(), rtg
        steps = int(seg.step.max()) + 1
        num = torch.zeros(steps, dtype=weight.dtype, device=weight.device).index_add_(
            0, seg.step, torch.where(mask, weight, 0.0)
        )
        cnt = torch.zeros_like(num).index_add_(0, seg.step, mask.to(num.dtype))
        return weight - (num / cnt.clamp_min(1))[seg.step], rtg


class ReferenceBaseline(MeanBaseline):
    """Returns minus a reference strategy's returns on the same inputs, then minus the batch
    mean of that difference (as ``MeanBaseline``); see the module docstring. Reads
    ``("next", "reference_reward")`` [..., T] (or [..., T, 1]) beside the reward."""

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*super().in_keys, ("next", self.keys.reference_reward)]

    def _advantage(self, b: Batch, weight: Tensor, rtg: Tensor) -> tuple[Tensor, Tensor]:
        key = ("next", self.keys.reference_reward)
        ref = _get(b.td, key, "the reference strategy's reward, for baseline='reference'")
        if ref.numel() != b.mask.numel():
            raise ValueError(f"{key!r} must have shape {tuple(b.shape)}, got {tuple(ref.shape)}")
        ref = torch.where(b.mask, ref.reshape(b.shape).double(), 0.0)
        g_ref = discounted_returns(ref, b.done, self.gamma, None).reshape(-1)
        return super()._advantage(b, weight - self._weight(b.segments, g_ref), rtg)


class CriticAdvantage(Returns):
    """Advantages from a critic V (a TensorDict module writing ``"state_value"``): G_t - V(y_t)
    with truncations bootstrapped by V (``estimator="mc"``), or GAE (``"gae"``), whose
    lambda-return is the value target.

    Args:
        critic: the value module.
        gamma, returns, normalize: as ``Returns``; ``returns`` must be a reward-to-go.
        estimator: ``"mc"`` or ``"gae"``.
        lmbda: GAE's lambda in [0, 1].
    """

    def __init__(self, critic: TensorDictModule, gamma: float = 0.99,
                 returns: ReturnKind = "reward_to_go", normalize: bool = False,
                 estimator: Literal["mc", "gae"] = "mc", lmbda: float = 0.95):  # fmt: skip
        if returns == "total":
            raise ValueError(
                "a critic baseline estimates the reward-to-go: use returns='reward_to_go' or "
                "'discounted_reward_to_go'"
            )
        if estimator not in ("mc", "gae"):
            raise ValueError(f"estimator must be 'mc' or 'gae', got {estimator!r}")
        if not 0 <= lmbda <= 1:
            raise ValueError(f"lmbda must be in [0, 1], got {lmbda}")
        super().__init__(gamma, returns, normalize)
        self.critic, self.estimator, self.lmbda = critic, estimator, float(lmbda)
        self._values: tuple[Tensor, Tensor] | None = None

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*super().in_keys, self.keys.observation, ("next", self.keys.observation)]

    def _critic_values(self, b: Batch) -> tuple[Tensor, Tensor]:
        """V(y_t), V(y_{t+1}) as [R, T] float64. The critic is evaluated once per distinct
        point: a next observation that is the row's following observation (every step but an
        episode's last) takes that one's value, so only the episodes' last next observations
        are evaluated on their own (about half the kernel sums of evaluating both)."""
        k = self.keys
        nxt = _get(b.td, ("next", k.observation), "next observation, for the critic")
        obs = _get(b.td, k.observation, "observation")
        shape = (*b.shape, obs.shape[-1])
        obs, nxt = obs.reshape(shape), nxt.reshape(shape)
        value = self.critic(b.td.empty().set(k.observation, obs))[k.value].reshape(b.shape)
        own = torch.ones(b.shape, dtype=torch.bool, device=obs.device)
        own[:, :-1] = (nxt[:, :-1] != obs[:, 1:]).any(-1)  # not the row's next observation
        next_value = torch.empty_like(value)
        next_value[:, :-1] = value[:, 1:]
        if bool(own.any()):
            rest = nxt[own]
            td = TensorDict({k.observation: rest}, batch_size=[rest.shape[0]], device=rest.device)
            next_value[own] = self.critic(td)[k.value].reshape(-1).to(value.dtype)
        return value.double(), next_value.double()

    def _bootstrap(self, b: Batch) -> Tensor:
        self._values = self._critic_values(b)
        ends_open = b.done & ~b.terminated
        ends_open[:, -1] = ~b.terminated[:, -1]  # a row's end cuts its trajectory
        return torch.where(ends_open & b.mask, self._values[1], 0.0)

    def _advantage(self, b: Batch, weight: Tensor, rtg: Tensor) -> tuple[Tensor, Tensor]:
        assert self._values is not None  # set by _bootstrap in the same forward
        value, next_value = self._values
        self._values = None
        if self.estimator == "mc":
            return weight - value.reshape(-1), rtg
        adv, target = generalized_advantage_estimate(
            self.gamma, self.lmbda, value.unsqueeze(-1), next_value.unsqueeze(-1),
            b.reward.unsqueeze(-1), b.done.unsqueeze(-1), b.terminated.unsqueeze(-1),
        )  # fmt: skip
        return adv.reshape(-1), target.reshape(-1)
