"""``algorithm=td3``: TD3 with a kernel actor, a deterministic off-policy functional actor-critic.

The replay buffer, the landmarks and the gradient step are ``OffPolicyLearner``'s
(``kernel_rl.run.learners.offpolicy``), the critics ``ActorCriticLearner``'s. The loss is
``KernelTD3Loss`` (``kernel_rl.objectives.td3``: the maths of TorchRL's ``TD3Loss`` on stacked
twin Q-networks): the critics fitted to

    r + gamma min_j Q'_j(s', clip(mu'(s') + clip(eps, +-noise_clip), box)),   eps ~ N(0, policy_noise^2)

(the target actor mu' and the target critics Q'_j follow softly), and the actor objective at the
replay states s_i

    L(f) = -mean_i Q_1(s_i, mu_f(s_i)),   mu_f(s) = the Gaussian head's mode, tanh-squashed f(s)

which depends on f only through f(s_i). The critics step at every gradient step; f (along the
captured functional gradient of L), any parametric part, and the targets every
``policy_delay``-th. The actor explores as TD3's does, with Gaussian noise around its mode: the
Gaussian head's log-std is held at log(``exploration_noise``) (pre-tanh), never trained.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.objectives.td3 import KernelTD3Loss
from kernel_rl.policy import policy_of
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.actor_critic import ActorCriticConfig, ActorCriticLearner

__all__ = ["TD3Config", "TD3Learner"]


@dataclass
class TD3Config(ActorCriticConfig):
    """``algorithm=td3`` (defaults as Stable-Baselines3's TD3): ``ActorCriticConfig``'s keys and
    the target policy smoothing's, the delay's and the exploration's (each key's doc and range
    on its field; the noises in the action's units, as TorchRL's ``TD3Loss`` adds them)."""

    name: str = "td3"
    lr: float = 1e-3
    hidden: list[int] = field(default_factory=lambda: [400, 300])
    policy_noise: float = knob(0.2, "the target policy smoothing's noise (action units)",
                               (0, 1e6, True, True))  # fmt: skip
    noise_clip: float = knob(0.5, "the clip of that noise (action units)", (0, 1e6, True, True))
    policy_delay: int = knob(2, "critic steps per actor and target step", (0, 1e6, False, True))
    exploration_noise: float = knob(0.1, "the pre-tanh std the actor explores with",
                                    (0, 1e3, False, True))  # fmt: skip


class TD3Learner(ActorCriticLearner):
    """TD3 with a kernel actor on a landmark basis (see the module docstring)."""

    name = "td3"
    Config = TD3Config
    gradient_producer = "FunctionCapture around KernelTD3Loss"

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        log_std = policy_of(actor).log_std
        assert log_std is not None  # check(): Box actions, the Gaussian head
        with torch.no_grad():
            log_std.fill_(math.log(cfg.algorithm.exploration_noise))
        log_std.requires_grad_(False)  # TD3 explores at a fixed noise
        super().__init__(cfg, actor, env, run_dir)

    def make_loss(self, actor: ProbabilisticActor, spec: TensorSpec, d: int) -> KernelTD3Loss:
        a = self.cfg.algorithm
        box = spec.space
        return KernelTD3Loss(
            actor, self.qvalue(d + int(spec.shape[-1]), 1), gamma=a.gamma,
            low=torch.as_tensor(box.low), high=torch.as_tensor(box.high),
            policy_noise=a.policy_noise, noise_clip=a.noise_clip,
        )  # fmt: skip

    def moves_actor(self) -> bool:
        """Every ``policy_delay``-th gradient step (the critics step at every one)."""
        return (self.updates + 1) % self.cfg.algorithm.policy_delay == 0

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        if shape.discrete:
            raise ValueError(
                f"algorithm=td3 on env.name={cfg.env.name}'s discrete actions: TD3's actor is "
                "deterministic on a Box; use algorithm=sac (its discrete loss) for discrete ones"
            )
        if cfg.policy.head not in ("auto", "gaussian"):
            raise ValueError(
                f"policy.head={cfg.policy.head} with algorithm=td3: its actor is the Gaussian "
                "head's mode (policy.head=auto picks it)"
            )
        if cfg.policy.state_log_std:
            raise ValueError(
                "policy.state_log_std=true with algorithm=td3: TD3 explores at the fixed "
                "algorithm.exploration_noise, it learns no log-std (use algorithm=sac)"
            )
        if cfg.policy.init_log_std != 0.0:
            raise ValueError(
                f"policy.init_log_std={cfg.policy.init_log_std} with algorithm=td3: TD3 explores "
                "at the fixed algorithm.exploration_noise (its log is the head's log-std); set "
                "that instead"
            )
