"""Functional-gradient objectives: batch REINFORCE, online GPOMDP, critics."""

from kernel_rl.objectives.critic import KernelRidgeCritic, make_mlp_critic
from kernel_rl.objectives.gpomdp import OnlineGPOMDP
from kernel_rl.objectives.reinforce import FunctionalReinforceLoss
from kernel_rl.objectives.returns import Segments, discounted_returns
from kernel_rl.objectives.score import HeadGeometry, ScoreTerms, functional_gradient, score_terms

__all__ = [
    "FunctionalReinforceLoss",
    "HeadGeometry",
    "KernelRidgeCritic",
    "OnlineGPOMDP",
    "ScoreTerms",
    "Segments",
    "discounted_returns",
    "functional_gradient",
    "make_mlp_critic",
    "score_terms",
]
