"""``algorithm=sac``: SAC with a kernel actor, an off-policy functional actor-critic.

The replay buffer, the landmarks and the gradient step are ``OffPolicyLearner``'s
(``kernel_rl.run.learners.offpolicy``), the critics ``ActorCriticLearner``'s. The loss is
``KernelSACLoss`` (``kernel_rl.objectives.sac``: the maths of TorchRL's ``SACLoss``, twin
Q-networks stacked with target copies, the automatic entropy temperature; for discrete actions
``DiscreteSACLoss``'s: Q(s, .) of every action, the policy's softmax or sigmoid logits as f, the
expectations over actions exact). At the replay states s_i, SAC's actor objective

    L(f) = mean_i [alpha log pi(a_i | s_i) - min_j Q_j(s_i, a_i)],   a_i = tanh-squashed f(s_i) + noise

depends on f only through f(s_i); each gradient step moves the critics, the temperature and the
Gaussian head's log-std by their Adam and f along the captured functional gradient of L, then
soft-updates the target Q-networks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig
from torchrl.data import TensorSpec
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.objectives.sac import KernelSACLoss
from kernel_rl.policy import ActionSpace
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.actor_critic import ActorCriticConfig, ActorCriticLearner

__all__ = ["MAX_TARGET_ENTROPY", "SACConfig", "SACLearner"]

#: the largest target entropy (nats) taken: the temperature's gradient is the entropy gap, and
#: Adam's second moment of a gap near 1e19 overflows float32 (auto is minus the action dimension)
MAX_TARGET_ENTROPY = 1e4


@dataclass
class SACConfig(ActorCriticConfig):
    """``algorithm=sac`` (defaults as rl-zoo3's SAC where it has one): ``ActorCriticConfig``'s
    keys and the temperature's (each key's doc and range on its field)."""

    name: str = "sac"
    alpha_init: float = knob(1.0, "the temperature's start", (0, 1e6, False, True))
    target_entropy: Any = knob("auto", "a number of nats, or auto (minus the action dimension)")


class SACLearner(ActorCriticLearner):
    """SAC with a kernel actor on a landmark basis (see the module docstring)."""

    name = "sac"
    Config = SACConfig
    gradient_producer = "FunctionCapture around KernelSACLoss"
    figures = ("loss_actor", "loss_qvalue", "alpha", "entropy")

    def make_loss(self, actor: ProbabilisticActor, spec: TensorSpec, d: int) -> KernelSACLoss:
        a = self.cfg.algorithm
        entropy = a.target_entropy if a.target_entropy == "auto" else float(a.target_entropy)
        common = dict(gamma=a.gamma, alpha_init=a.alpha_init, target_entropy=entropy)
        space = ActionSpace.from_spec(spec)
        if space.discrete:  # Q(s, .) of every action, the exact expectation
            n = int(space.n)
            return KernelSACLoss(actor, self.qvalue(d, n), num_actions=n, **common)
        dim = int(spec.shape[-1])
        return KernelSACLoss(actor, self.qvalue(d + dim, 1), action_dim=dim, **common)

    def extra_groups(self) -> list[dict[str, Any]]:
        return [{"params": [self.loss.log_alpha], "lr": self.cfg.algorithm.lr, "name": "alpha"}]

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        a = cfg.algorithm
        entropy = a.target_entropy
        number = isinstance(entropy, int | float) and not isinstance(entropy, bool)
        if entropy != "auto" and not (number and abs(entropy) <= MAX_TARGET_ENTROPY):
            raise ValueError(
                f"algorithm.target_entropy must be auto or a number within "
                f"+-{MAX_TARGET_ENTROPY:g} nats (beyond it the temperature's Adam overflows), got "
                f"{entropy!r}"
            )
        head = cfg.policy.head
        if (head == "gaussian") if shape.discrete else (head in ("sigmoid", "softmax")):
            kind = "discrete" if shape.discrete else "Box"
            raise ValueError(
                f"policy.head={cfg.policy.head} with algorithm=sac on env.name={cfg.env.name}'s "
                f"{kind} actions: SAC's actor is the Gaussian head for Box actions, the softmax "
                "or sigmoid head's logits for discrete ones (policy.head=auto picks it)"
            )
