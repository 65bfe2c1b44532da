"""Functional-gradient objectives: advantage estimators, batch REINFORCE, online GPOMDP,
critics, the off-policy losses on replay samples (``TDLoss``): the actor-critics' on stacked
critics (SAC, TD3) and DQN's on a kernel Q-function."""

from kernel_rl.objectives.actor_critic import ActorCriticLoss, QEnsemble
from kernel_rl.objectives.advantage import (
    CriticAdvantage,
    MeanBaseline,
    ReferenceBaseline,
    Returns,
)
from kernel_rl.objectives.critic import Critic, KernelRidgeCritic, MLPCritic
from kernel_rl.objectives.dqn import KernelDQNLoss
from kernel_rl.objectives.gpomdp import OnlineGPOMDP
from kernel_rl.objectives.reinforce import IMPORTANCE, FunctionalReinforceLoss
from kernel_rl.objectives.returns import Segments, discounted_returns
from kernel_rl.objectives.sac import KernelSACLoss
from kernel_rl.objectives.score import HeadGeometry, ScoreTerms, functional_gradient, score_terms
from kernel_rl.objectives.td3 import KernelTD3Loss
from kernel_rl.objectives.temporal_difference import TDLoss

__all__ = [
    "ActorCriticLoss",
    "Critic",
    "CriticAdvantage",
    "FunctionalReinforceLoss",
    "IMPORTANCE",
    "KernelDQNLoss",
    "HeadGeometry",
    "KernelSACLoss",
    "KernelTD3Loss",
    "KernelRidgeCritic",
    "MLPCritic",
    "MeanBaseline",
    "OnlineGPOMDP",
    "QEnsemble",
    "ReferenceBaseline",
    "Returns",
    "ScoreTerms",
    "Segments",
    "TDLoss",
    "discounted_returns",
    "functional_gradient",
    "score_terms",
]
