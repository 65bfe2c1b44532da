"""Functional gradient ascent on f: ``FunctionalOptimizer`` with its strategies, the basis a
direction is solved on (``bases``), the direction (``directions``) and the step rule
(``steps``), each a registry of classes that declare what they need."""

from kernel_rl.optim.bases import (
    BASES,
    AutoBasis,
    Basis,
    GridBasis,
    LandmarkBasis,
    RandomBasis,
    SampleBasis,
    make_basis,
)
from kernel_rl.optim.directions import DIRECTIONS, Direction, NaturalDirection, VanillaDirection
from kernel_rl.optim.optimizer import FunctionalOptimizer
from kernel_rl.optim.steps import (
    STEP_RULES,
    AdaptiveKLStep,
    ConstantStep,
    DecayStep,
    KLDecayStep,
    KLStep,
    NormDecayStep,
    NormStep,
    StepRule,
)

__all__ = [
    "BASES",
    "DIRECTIONS",
    "STEP_RULES",
    "AutoBasis",
    "Basis",
    "GridBasis",
    "LandmarkBasis",
    "RandomBasis",
    "SampleBasis",
    "make_basis",
    "Direction",
    "NaturalDirection",
    "VanillaDirection",
    "FunctionalOptimizer",
    "StepRule",
    "ConstantStep",
    "DecayStep",
    "NormStep",
    "NormDecayStep",
    "KLStep",
    "KLDecayStep",
    "AdaptiveKLStep",
]
