"""``algorithm=dqn``: DQN with a kernel Q-function, an off-policy functional value learner.

The replay buffer, the landmarks and the gradient step are ``OffPolicyLearner``'s
(``kernel_rl.run.learners.offpolicy``). Q(s, .) is the kernel actor's f on the landmarks (the
softmax head's logits, one per action; plus any parametric part, ``policy=kernel_linear``), fitted
by ``KernelDQNLoss`` (``kernel_rl.objectives.dqn``: TorchRL's ``DQNLoss`` maths, SB3's Huber loss)
to r + gamma max_a Q'(s', a), with Q' a target copy of the whole actor updated every
``target_update_interval`` gradient steps (Q' <- (1 - tau) Q' + tau Q; tau = 1, SB3's, a copy).
The loss depends on f only through f(s_i), so each gradient step moves f along its captured
functional gradient (``algorithm.actor_update``: Adam on the coefficients at ``actor_lr`` by
default) and the parametric part by Adam at ``policy.parametric_lr``.

The collector acts epsilon-greedily on Q (``kernel_rl.epsilon_greedy``), eps falling linearly
from ``exploration_initial_eps`` to ``exploration_final_eps`` over the first
``exploration_fraction`` of the run's env steps, as SB3's schedule does; the greedy action is
the policy's mode, which evaluation and ``predict`` take. Unlike SB3's DQN, no gradient is
clipped (SB3 clips the network's at norm 10): f's coefficients and the parametric part step by
Adams of their own, whose steps do not grow with the gradient's scale.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.epsilon_greedy import EpsilonGreedy
from kernel_rl.objectives.dqn import LOSS_FUNCTIONS, KernelDQNLoss
from kernel_rl.run.checks import choices
from kernel_rl.run.collectors import COLLECTORS
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.offpolicy import OffPolicyConfig, OffPolicyLearner

__all__ = ["DQNConfig", "DQNLearner", "epsilon"]


@dataclass
class DQNConfig(OffPolicyConfig):
    """``algorithm=dqn`` (defaults as Stable-Baselines3's DQN, its env-step counts converted to
    gradient steps where TorchRL counts those): ``OffPolicyConfig``'s keys, the target's and the
    exploration schedule's (each key's doc and range on its field)."""

    name: str = "dqn"
    learning_starts: int = 100
    batch_size: int = 32
    tau: float = 1.0
    utd: float = 0.25
    train_freq: int | None = 4
    target_update_interval: int = knob(
        2500, "gradient steps between the target's updates (SB3's 10000 env steps at utd 0.25)",
        (0, 1e9, False, True),
    )  # fmt: skip
    exploration_fraction: float = knob(0.1, "the share of the run's env steps eps falls over",
                                       (0, 1, True, True))  # fmt: skip
    exploration_initial_eps: float = knob(1.0, "eps at the first env step", (0, 1, True, True))
    exploration_final_eps: float = knob(0.05, "eps from the end of the fall on",
                                        (0, 1, True, True))  # fmt: skip
    loss_function: str = knob("smooth_l1", "smooth_l1 (Huber, SB3's) | l2 (TorchRL's default)")
    double: bool = knob(False, "Double DQN's target: the online Q picks the action at s'")


def epsilon(step: int, total: int, initial: float, final: float, fraction: float) -> float:
    """eps after ``step`` of ``total`` env steps: ``initial`` falling linearly to ``final`` over
    the first ``fraction`` of them (SB3's ``get_linear_fn``), ``final`` from then on."""
    span = fraction * total
    progress = 1.0 if span <= 0 else min(1.0, step / span)
    return initial * (1.0 - progress) + final * progress


class DQNLearner(OffPolicyLearner):
    """DQN with a kernel Q-function on a landmark basis (see the module docstring)."""

    name = "dqn"
    Config = DQNConfig
    gradient_producer = "FunctionCapture around KernelDQNLoss"
    figures = ("loss", "q_value")

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        #: the collector's exploration around the greedy action, eps set from the schedule
        self.greedy = EpsilonGreedy(actor, self.eps())

    def make_loss(self, actor: ProbabilisticActor, spec: TensorSpec, d: int) -> KernelDQNLoss:
        a = self.cfg.algorithm
        return KernelDQNLoss(actor, gamma=a.gamma, loss_function=a.loss_function, double=a.double)

    def behaviour(self, policy: TensorDictModuleBase) -> TensorDictModuleBase:
        """The actor followed by its epsilon-greedy exploration."""
        return TensorDictSequential(policy, self.greedy)

    def eps(self) -> float:
        """eps for the next collection, from the env steps so far."""
        a = self.cfg.algorithm
        total = a.iterations * self.frames_per_batch(self.cfg)
        return epsilon(
            self.env_steps, total, a.exploration_initial_eps, a.exploration_final_eps,
            a.exploration_fraction,
        )  # fmt: skip

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        metrics = super().update(batch, iteration)
        self.greedy.set_eps(eps := self.eps())
        metrics["train/eps"] = eps
        return metrics

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self.greedy.set_eps(self.eps())

    def moves_targets(self) -> bool:
        """Every ``target_update_interval``-th gradient step."""
        return (self.updates + 1) % self.cfg.algorithm.target_update_interval == 0

    @classmethod
    def fill_defaults(cls, cfg: DictConfig) -> None:
        """``policy.head=auto`` is the softmax head: one Q-value per action, two actions too."""
        super().fill_defaults(cfg)
        if cfg.policy.head == "auto":
            cfg.policy.head = "softmax"

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        a = cfg.algorithm
        if not shape.discrete:
            raise ValueError(
                f"algorithm=dqn on env.name={cfg.env.name}'s Box actions: DQN's greedy action is "
                "an argmax over discrete actions; use algorithm=sac or algorithm=td3"
            )
        if cfg.policy.head != "softmax":
            raise ValueError(
                f"policy.head={cfg.policy.head} with algorithm=dqn: its Q-values are the softmax "
                "head's logits, one per action (policy.head=auto picks it)"
            )
        choices("algorithm.loss_function", a.loss_function, LOSS_FUNCTIONS)
        if cfg.policy.noise != "white":
            raise ValueError(
                f"policy.noise={cfg.policy.noise} with algorithm=dqn: DQN explores "
                "epsilon-greedily (algorithm.exploration_*), not by the head's sampling noise"
            )
        if not COLLECTORS.get(cfg.collector.name).in_process:
            raise ValueError(
                f"algorithm=dqn sets its exploration's eps in the learner's process: use "
                f"collector=sync, not collector={cfg.collector.name}"
            )
        if a.exploration_final_eps > a.exploration_initial_eps:
            raise ValueError(
                f"algorithm.exploration_final_eps={a.exploration_final_eps} above "
                f"algorithm.exploration_initial_eps={a.exploration_initial_eps}: eps falls"
            )
