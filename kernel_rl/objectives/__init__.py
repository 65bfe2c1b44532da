"""Functional-gradient objectives: advantage estimators, batch REINFORCE, online GPOMDP,
critics."""

from kernel_rl.objectives.advantage import (
    CriticAdvantage,
    MeanBaseline,
    ReferenceBaseline,
    Returns,
)
from kernel_rl.objectives.critic import Critic, KernelRidgeCritic, MLPCritic
from kernel_rl.objectives.gpomdp import OnlineGPOMDP
from kernel_rl.objectives.reinforce import IMPORTANCE, FunctionalReinforceLoss
from kernel_rl.objectives.returns import Segments, discounted_returns
from kernel_rl.objectives.score import HeadGeometry, ScoreTerms, functional_gradient, score_terms

__all__ = [
    "Critic",
    "CriticAdvantage",
    "FunctionalReinforceLoss",
    "IMPORTANCE",
    "HeadGeometry",
    "KernelRidgeCritic",
    "MLPCritic",
    "MeanBaseline",
    "OnlineGPOMDP",
    "ReferenceBaseline",
    "Returns",
    "ScoreTerms",
    "Segments",
    "discounted_returns",
    "functional_gradient",
    "score_terms",
]
