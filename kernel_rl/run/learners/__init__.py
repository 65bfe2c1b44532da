"""Learners: each algorithm behind one interface (``kernel_rl.run.learners.base.Learner``), with
the parts, config schema, checks and checkpoint state it owns. ``LEARNERS`` maps
``algorithm.name`` to its class: ``batch`` (§3), ``online`` (Algorithm 1), ``sac`` and ``td3``
(off-policy functional actor-critics on a replay buffer, ``ActorCriticLearner``) and ``dqn`` (a
kernel Q-function on one), each an ``OffPolicyLearner`` whose f moves by one of
``ACTOR_UPDATES``)."""

from kernel_rl.run.learners.actor_update import ACTOR_UPDATES, ActorUpdate
from kernel_rl.run.learners.base import (
    LEARNERS,
    FunctionalConfig,
    FunctionalLearner,
    Learner,
    LearnerConfig,
    load_optimizer,
)
from kernel_rl.run.learners.batch import BatchConfig, BatchLearner, chronological, episodes_mask
from kernel_rl.run.learners.offpolicy import OffPolicyConfig, OffPolicyLearner
from kernel_rl.run.learners.online import OnlineConfig, OnlineLearner
from kernel_rl.run.learners.sac import SACConfig, SACLearner
from kernel_rl.run.learners.td3 import TD3Config, TD3Learner

__all__ = [
    "ACTOR_UPDATES",
    "LEARNERS",
    "ActorUpdate",
    "BatchConfig",
    "BatchLearner",
    "FunctionalConfig",
    "FunctionalLearner",
    "Learner",
    "LearnerConfig",
    "OffPolicyConfig",
    "OffPolicyLearner",
    "OnlineConfig",
    "OnlineLearner",
    "SACConfig",
    "SACLearner",
    "TD3Config",
    "TD3Learner",
    "chronological",
    "episodes_mask",
    "load_optimizer",
]
