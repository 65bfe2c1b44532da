"""The off-policy actor-critics' shared part: an ``OffPolicyLearner`` whose loss fits its own
critic, twin MLP Q-networks stacked as one ensemble (``kernel_rl.objectives.actor_critic``),
beside the kernel actor (``algorithm=sac``, ``algorithm=td3``).

The critics, the loss's own parameters (``extra_groups``: SAC's temperature) and the Gaussian
head's log-std step by the learner's one fused Adam at ``algorithm.lr``, each a named group
before the actor's parametric part; ``algorithm.compile`` evaluates the ensembles through
``torch.compile`` (eager where it is unavailable).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.objectives.actor_critic import ActorCriticLoss, QEnsemble
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.offpolicy import OffPolicyConfig, OffPolicyLearner, actor_groups

__all__ = ["ActorCriticConfig", "ActorCriticLearner"]


@dataclass
class ActorCriticConfig(OffPolicyConfig):
    """``OffPolicyConfig``'s keys and the critics' (each key's doc and range on its field)."""

    lr: float = knob(3e-4, "the critics', temperature's and log-std's Adam rate",
                     (0, 1, False, True))  # fmt: skip
    hidden: list[int] = knob([256, 256], "the twin Q-networks' hidden widths")
    compile: bool = knob(False, "the critic ensembles through torch.compile")


class ActorCriticLearner(OffPolicyLearner):
    """A kernel actor and twin MLP critics (see the module docstring); a subclass builds its
    ``ActorCriticLoss`` (``make_loss``, with ``qvalue``) and may add Adam groups
    (``extra_groups``)."""

    Config = ActorCriticConfig
    loss: ActorCriticLoss

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        if cfg.algorithm.compile:
            self.loss.compile_critics(dynamic=False)

    def qvalue(self, inputs: int, outputs: int) -> QEnsemble:
        """Twin Q-networks of ``algorithm.hidden`` ReLU layers on the run's device, from
        ``inputs`` features (d, plus the action dimension for Q(s, a)) to ``outputs``."""
        a = self.cfg.algorithm
        return QEnsemble(2, inputs, outputs, list(a.hidden), device=self.cfg.device)

    def adam_groups(self) -> list[dict[str, Any]]:
        """The critics', the loss's own (``extra_groups``), the actor's log-std (at
        ``algorithm.lr``) and its parametric part (at ``policy.parametric_lr``), in that order."""
        a = self.cfg.algorithm
        return [
            {"params": list(self.loss.qvalue.parameters()), "lr": a.lr, "name": "critic"},
            *self.extra_groups(),
            *actor_groups(self.actor, a.lr, self.cfg.policy.parametric_lr),
        ]

    def extra_groups(self) -> list[dict[str, Any]]:
        """The loss's Adam groups besides the critics' (SAC: the temperature's), named."""
        return []
