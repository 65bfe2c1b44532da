"""State-dependent exploration: the sampling noise of each env copy is a random function of the
state, fixed for a batch (gSDE, Raffin et al. 2022, in function space).

With white noise a Gaussian head draws each step's noise afresh, so a car that needs to push the
same way for a hundred steps (Mountain Car's swing) explores by a random walk. ``FunctionNoise``
draws, per env copy and action channel, a random function

    eps_c(z) = w_c . phi(z) / ||phi(z)||,   phi(z) = cos(Omega z / lengthscale + b) in R^D,
    w_c ~ N(0, I_D),  Omega [D, d] from the policy kernel's spectral measure,  b ~ U[0, 2 pi),

(the lengthscale the policy kernel's, or the noise's own: a longer one makes each function
smoother, nearly linear across the box, as gSDE's noise is linear in the policy's features),
mixed with white noise as sqrt(rho) eps_c(z) + sqrt(1 - rho) xi, xi ~ N(0, 1) afresh at each step
(``correlation`` rho in (0, 1]: the share of the variance that is a function of the state),

on the policy's normalised observations z, and samples the action from it: a Gaussian head's
u = transform(loc + scale * eps), a discrete head's argmax(logits + G) with G = -log(-log
Phi(eps)) a standard Gumbel (the Gumbel-max trick). For fixed features eps_c(z) ~ N(0, 1) at every
z over the draw of w_c, so each action's law given its state is exactly the head's and the
learner's log-probabilities are unchanged; what changes is that the noise at two states has
correlation rho phi(z) . phi(z') / (||phi(z)|| ||phi(z')||), which tends to rho k(z, z') as D grows
(random Fourier features; its RMS error against k is about 1 / sqrt(D): 0.06 at the default
D = 256, 0.02 at 2048, over pairs of uniform points in the box, ``tests/test_noise.py``): nearby
states explore alike, distant ones independently. Like gSDE,
the per-step likelihood ratios then ignore the correlation over a trajectory (the joint law of a
batch's actions is not the product of its steps' laws).

``redraw_(seed)`` draws the copies' functions for a batch (w only: Omega and b are drawn once);
under deterministic interaction (evaluation, ``predict``) the module passes the actor's mode
through.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, TensorDictModuleBase, interaction_type
from torch import Tensor
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import KernelPolicy, policy_of
from kernel_rl.rkhs.kernels import StationaryKernel, has_random_features

__all__ = ["FunctionNoise"]


class FunctionNoise(TensorDictModuleBase):
    """Re-samples a kernel actor's ``action`` and ``action_log_prob`` from state-dependent noise.

    Put it after the actor in the collector's policy (``TensorDictSequential(actor, noise)``): it
    reads the observation and the head's parameters the actor wrote (``loc``/``scale`` or
    ``logits``) and overwrites the action with the one its copy's random function gives.

    Args:
        actor: the kernel actor (``make_kernel_actor``); its kernel must be stationary with a
            spectral sampler (RBF, Laplacian, Matern).
        copies: B, the env copies the collector steps at once (the tensordict's batch size).
        features: D, the random Fourier features per function (>= 1).
        seed: the first batch's draw (later ones: ``redraw_``).
        lengthscale: the functions' lengthscale in normalised observation units (> 0); None:
            the policy kernel's (read at each draw of eps, so ``kernel.lengthscale=auto``'s fit
            applies).
        correlation: rho in (0, 1], the share of each step's noise variance that is the
            copy's function (the rest white, from torch's global generator).
    """

    w: Tensor
    omega: Tensor
    phase: Tensor

    def __init__(
        self,
        actor: ProbabilisticActor,
        copies: int,
        features: int = 256,
        seed: int = 0,
        lengthscale: float | None = None,
        correlation: float = 1.0,
    ):
        super().__init__()
        if not (isinstance(copies, int) and copies >= 1):
            raise ValueError(f"copies must be an int >= 1, got {copies!r}")
        if not (isinstance(features, int) and features >= 1):
            raise ValueError(f"features must be an int >= 1, got {features!r}")
        if lengthscale is not None and not (math.isfinite(lengthscale) and lengthscale > 0):
            raise ValueError(f"lengthscale must be finite and > 0 (or None), got {lengthscale!r}")
        self.lengthscale = None if lengthscale is None else float(lengthscale)
        if not 0 < correlation <= 1:
            raise ValueError(f"correlation must be in (0, 1], got {correlation!r}")
        self.correlation = float(correlation)
        policy = policy_of(actor)
        kernel = policy.function.kernel
        if not has_random_features(kernel):
            raise ValueError(
                f"state-dependent noise needs a stationary kernel with a spectral sampler (RBF, "
                f"Laplacian, Matern), got {type(kernel).__name__}"
            )
        # read, not owned: a tuple keeps them out of this module's parameters and state
        self._parts = (
            policy,
            cast(StationaryKernel, kernel),
            actor.module[-1],
        )  # [-1]: the distribution module
        self.obs_key = cast(str, policy.in_keys[0])  # make_kernel_actor's: a str
        self.action_key = cast(str, self.distribution.out_keys[0])
        self.log_prob_key = cast(str, actor.log_prob_key)
        self.in_keys = [self.obs_key, *self.distribution.in_keys]
        self.out_keys = [self.action_key, self.log_prob_key]
        self.discrete = policy.head != "gaussian"
        # one channel per action dimension or logit (the sigmoid head's two: 0 and f; a
        # state-dependent log-std's f has two outputs per action dimension)
        channels = policy.function.output_dim // (1 + policy.state_log_std) + (
            policy.head == "sigmoid"
        )
        self.copies, self.features, self.channels = copies, features, channels
        device = policy.function.centres.device
        g = torch.Generator().manual_seed(int(seed))
        d = policy.function.input_dim
        self.register_buffer("omega", self.kernel.spectral_sample(features, d, g).to(device))
        self.register_buffer("phase", (2 * math.pi * torch.rand(features, generator=g,
                                                                 dtype=torch.float64)).to(device))  # fmt: skip
        self.register_buffer("w", torch.empty(copies, channels, features, dtype=torch.float64,
                                              device=device))  # fmt: skip
        self.redraw_(seed)

    @property
    def policy(self) -> KernelPolicy:
        return self._parts[0]

    @property
    def kernel(self) -> StationaryKernel:
        return self._parts[1]

    @property
    def distribution(self) -> ProbabilisticTensorDictModule:
        return self._parts[2]

    @torch.no_grad()
    def redraw_(self, seed: int) -> None:
        """Draw every copy's functions afresh (w), reproducibly from ``seed``."""
        g = torch.Generator().manual_seed(int(seed))
        self.w.copy_(torch.randn(self.w.shape, generator=g, dtype=torch.float64))

    def noise(self, observation: Tensor) -> Tensor:
        """eps [B, channels] at observations [B, d]: one N(0, 1) value per copy and channel."""
        if observation.shape[:-1] != (self.copies,):
            raise ValueError(
                f"FunctionNoise draws for {self.copies} env copies, got observations of shape "
                f"{tuple(observation.shape)}"
            )
        z = self.policy.normalizer(observation.to(torch.float64))
        scaled = self.kernel.scale_inputs(z) if self.lengthscale is None else z / self.lengthscale
        phi = torch.cos(scaled @ self.omega.T + self.phase)  # [B, D]
        phi = phi / phi.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        eps = torch.einsum("bcd,bd->bc", self.w, phi)
        if self.correlation == 1:
            return eps
        white = torch.randn(eps.shape, dtype=eps.dtype, device=eps.device)
        return math.sqrt(self.correlation) * eps + math.sqrt(1 - self.correlation) * white

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if interaction_type() not in (None, ExplorationType.RANDOM):
            return tensordict  # evaluation: the actor's mode stands
        eps = self.noise(tensordict.get(self.obs_key))
        dist = self.distribution.get_dist(tensordict)
        if self.discrete:
            logits = tensordict.get("logits").to(torch.float64)
            gumbel = -torch.log((-torch.special.log_ndtr(eps)).clamp_min(1e-300))
            index = (logits + gumbel).argmax(-1)
            template = tensordict.get(self.action_key)
            action = (
                torch.nn.functional.one_hot(index, self.channels).to(template.dtype)
                if template.shape == logits.shape
                else index.to(template.dtype)
            )
        else:
            loc, scale = tensordict.get("loc"), tensordict.get("scale")
            action = loc + scale * eps.to(loc.dtype)
            assert isinstance(dist, torch.distributions.TransformedDistribution)  # TanhNormal
            for transform in dist.transforms:
                action = transform(action)
        tensordict.set(self.action_key, action)
        tensordict.set(self.log_prob_key, dist.log_prob(action))
        return tensordict
