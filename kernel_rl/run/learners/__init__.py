"""Learners: each algorithm behind one interface (``kernel_rl.run.learners.base.Learner``), with
the parts, config schema, checks and checkpoint state it owns. ``LEARNERS`` maps
``algorithm.name`` to its class: ``batch`` (§3), ``online`` (Algorithm 1), ``sac`` (an
off-policy functional actor-critic on a replay buffer)."""

from kernel_rl.run.learners.base import (
    LEARNERS,
    FunctionalConfig,
    FunctionalLearner,
    Learner,
    LearnerConfig,
    load_optimizer,
)
from kernel_rl.run.learners.batch import BatchConfig, BatchLearner, chronological, episodes_mask
from kernel_rl.run.learners.online import OnlineConfig, OnlineLearner
from kernel_rl.run.learners.sac import SACConfig, SACLearner

__all__ = [
    "LEARNERS",
    "BatchConfig",
    "BatchLearner",
    "FunctionalConfig",
    "FunctionalLearner",
    "Learner",
    "LearnerConfig",
    "OnlineConfig",
    "OnlineLearner",
    "SACConfig",
    "SACLearner",
    "chronological",
    "episodes_mask",
    "load_optimizer",
]
