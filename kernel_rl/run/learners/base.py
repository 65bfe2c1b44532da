"""What a learner is: one algorithm, with its own config node, parts, checks and checkpoint state.

The training loop (``kernel_rl.run.loop``) collects a batch with the run's actor and hands it to
the learner's ``update``; everything else an algorithm needs (its loss, critics, optimisers, replay
store, random generators) the learner builds itself from the config, in ``__init__``, and says
what of it a checkpoint holds (``state_dict`` / ``load_state_dict``, in plain values, tensors and
TensorDicts). A new algorithm is one ``Learner`` subclass (it registers under its ``name``:
``algorithm.name``) with its config schema (``Config``, a dataclass of ``LearnerConfig``'s keys
and its own) and one YAML file ``configs/algorithm/<name>.yaml``.

A learner declares how its batches are collected (``steps_per_batch``, ``resets_each_batch``),
the config groups it reads besides ``algorithm`` (``uses``: a run that picks an option of a group
it ignores is refused), its other config rules (``check``) and the metric a progress bar shows
(``progress_key``); each key of its ``Config`` carries its own doc and range
(``kernel_rl.run.knobs.knob``).

``FunctionalLearner`` is the base of the learners that step f with a ``FunctionalOptimizer``
(direction, step rule, basis and norm regularisation from ``algorithm.*``, compression from the
``compression`` group); it refuses a strategy that needs a gradient field its producer lacks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, cast

import torch
from omegaconf import MISSING, DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.gradient import FunctionalGradient, require
from kernel_rl.objectives.exploration import ExplorationBonus
from kernel_rl.optim import (
    BASES,
    DIRECTIONS,
    STEP_RULES,
    Basis,
    Direction,
    FunctionalOptimizer,
    StepRule,
    make_basis,
)
from kernel_rl.optim.bases import GRID_MAX_DIM, GridBasis
from kernel_rl.policy import policy_of
from kernel_rl.registry import Registry
from kernel_rl.rkhs.compression import COMPRESSORS
from kernel_rl.rkhs.kernels import Kernel
from kernel_rl.rkhs.lengthscale import AUTO
from kernel_rl.run.builders import make_optimizer
from kernel_rl.run.checks import build_node, choices
from kernel_rl.run.collectors import COLLECTORS
from kernel_rl.run.fitting import fit_lengthscales, fit_normalizers
from kernel_rl.run.knobs import knob

__all__ = [
    "LEARNERS",
    "FunctionalConfig",
    "FunctionalLearner",
    "Learner",
    "LearnerConfig",
    "build_strategies",
    "load_optimizer",
]

LEARNERS: Registry[Learner] = Registry("algorithm", package=__package__)


@dataclass
class LearnerConfig:
    """The keys every learner has (each one's doc and range on its field)."""

    name: str = knob(MISSING, "the registered learner")
    iterations: int = knob(8, "batches collected and learned from", (0, 1e9, False, True))
    gamma: float = knob(0.98, "the discount (also the evaluation's, unless eval.gamma)",
                        (0, 1, True, True))  # fmt: skip


#: the docs of the strategy keys (``algorithm.direction``, ``algorithm.step``)
DIRECTION_DOC = "algorithm/direction=vanilla | natural: g's preconditioner, its arguments here"
STEP_DOC = "algorithm/step=<rule>: the step's length rule, its arguments here"


def strategy(name: str, doc: str | None = None, **arguments: Any) -> Any:
    """A field whose default is the strategy node ``{"_target_": "kernel_rl.optim.<name>",
    **arguments}``, as its YAML under ``configs/algorithm/direction`` or ``step`` writes it (a
    ``Direction`` or a ``StepRule``, built by ``_target_``); ``doc`` its one-line doc (none: a
    redeclaration keeps its base's, ``kernel_rl.run.knobs``)."""
    return field(
        default_factory=lambda: {"_target_": f"kernel_rl.optim.{name}", **arguments},
        metadata={"doc": doc} if doc is not None else {},
    )


@dataclass
class FunctionalConfig(LearnerConfig):
    """A functional optimizer's keys (each one's doc and range on its field): ``direction``
    builds a ``Direction``, ``step`` a ``StepRule`` (by ``_target_``), ``basis`` names a
    registered ``Basis`` (samples: g itself, O(N^2); batch: ``basis_size`` random visited points;
    landmarks: k-means++ seeding of them; grid; auto: grid for d <= 3)."""

    direction: Any = strategy("NaturalDirection", DIRECTION_DOC, fisher_regularization=1e-3,
                              fisher_samples=None)  # fmt: skip
    step: Any = strategy("KLStep", STEP_DOC, max_kl=0.2, at_basis=False)
    basis: str = knob("auto", "samples | batch | landmarks | grid | auto: the basis g is solved on")
    basis_size: int = knob(625, "the basis's points (grid: at least 2^d)", (0, 1e6, False, True))
    regularization: float = knob(0.0, "lambda of the norm penalty (eq. 2)",
                                 (0, math.inf, True, False))  # fmt: skip


def build_strategies(
    cfg: DictConfig, provides: frozenset[str], producer: str
) -> tuple[Direction, StepRule]:
    """The direction and step rule ``cfg.algorithm`` builds (ValueError naming the key), each
    refused if it needs a gradient field that the learner's ``producer`` (what computes its
    gradients) does not provide (``provides``)."""
    a = cfg.algorithm
    who = f"algorithm={a.name}'s {producer}"
    direction = cast(Direction, build_node("algorithm.direction", a.direction, DIRECTIONS))
    extra = {"reject_worse": a.reject_worse} if "reject_worse" in a else {}
    step = cast(StepRule, build_node("algorithm.step", a.step, STEP_RULES, **extra))
    for key, strategy in (("direction", direction), ("step", step)):
        require(strategy.needs, provides, f"algorithm.{key}={strategy.name}", who)
    return direction, step


def load_optimizer(optimizer: torch.optim.Optimizer, state: dict) -> None:
    """Load a torch optimizer's state, keeping its configured learning rates (not the saved
    ones: a resume may change them with ``resume_allow_changes``)."""
    lrs = [group["lr"] for group in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, lr in zip(optimizer.param_groups, lrs, strict=True):
        group["lr"] = lr


class Learner:
    """One algorithm's update from a collected batch [B, T], with the parts it builds.

    Args:
        cfg: the validated run config (``cfg.algorithm`` is the learner's own node).
        actor: the run's ``make_kernel_actor`` actor (the collector acts with it).
        env: the training env (its specs).
        run_dir: the run's directory (for state too large for a checkpoint file).
    """

    name: ClassVar[str]
    #: the schema of ``cfg.algorithm``
    Config: ClassVar[type[LearnerConfig]] = LearnerConfig
    #: the config groups the learner reads besides ``algorithm`` (a run choosing an option of
    #: another group, other than ``none``, is refused)
    uses: ClassVar[tuple[str, ...]] = ()
    #: the training metric a progress bar shows
    progress_key: ClassVar[str] = "train/return_mean"
    #: ``policy.normalize`` when the config leaves it null
    normalize: ClassVar[str] = "bounds"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:  # a base without a name of its own is not an option
            LEARNERS.add(cls)

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        self.cfg, self.actor, self.run_dir = cfg, actor, run_dir
        #: the folder of the checkpoint ``load_state_dict`` reads (set by the loop's resume):
        #: files that a state names beside its checkpoint are found relative to it
        self.checkpoint_dir = run_dir
        #: the last functional gradient (for the run's gradient plot), or None
        self.last_gradient: FunctionalGradient | None = None
        #: the ``exploration`` group's bonus, built by a learner that reads the group, or None
        self.bonus: ExplorationBonus | None = None

    @classmethod
    def steps_per_batch(cls, cfg: DictConfig) -> int:
        """Steps per env copy in each collected batch."""
        return int(cfg.env.max_steps)

    @classmethod
    def resets_each_batch(cls, cfg: DictConfig) -> bool:
        """Whether the collector resets every env copy at each batch (else episodes carry over,
        and a checkpoint holds them: ``kernel_rl.run.episodes``); the base: it does."""
        return True

    @classmethod
    def frames_per_batch(cls, cfg: DictConfig) -> int:
        """Env steps in one collected batch: env copies x steps per copy x workers."""
        workers = COLLECTORS.get(cfg.collector.name).workers(cfg)
        return cfg.env.batch_size * cls.steps_per_batch(cfg) * workers

    @classmethod
    def stored_batches(cls, cfg: DictConfig) -> int:
        """Batches the learner keeps besides the current one (the memory estimate's)."""
        return 0

    @classmethod
    def fill_defaults(cls, cfg: DictConfig) -> None:
        """Fill in the keys whose defaults depend on the learner or the rest of the config (in
        place, before the ranges are checked): the base sets a null ``policy.normalize`` to
        the learner's ``normalize``."""
        if cfg.policy.normalize is None:
            cfg.policy.normalize = cls.normalize

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        """ValueError naming the keys of a combination this algorithm cannot honour, now that
        the env's observation size and action kind are known (the base refuses nothing)."""

    @classmethod
    def check_budget(cls, cfg: DictConfig) -> None:
        """ValueError naming the keys of a training budget that would learn nothing (checked
        for training only, not by ``python -m kernel_rl.evaluate``; the base refuses nothing)."""

    def behaviour(self, policy: TensorDictModuleBase) -> TensorDictModuleBase:
        """The collector's policy, from the actor (with any sampling noise after it): the
        base's acts as it is (DQN's adds its epsilon-greedy exploration)."""
        return policy

    def modules(self) -> dict[str, nn.Module]:
        """The learner's networks that read observations, by name: their normalisers are
        fitted on the first batch like the actor's, and their kernels keep the configured
        lengthscales on a resume (the base's: the exploration bonus's kernel)."""
        if self.bonus is None:
            return {}
        return {"exploration": nn.ModuleDict({"kernel": self.bonus.kernel})}

    def kernels_like_policy(self) -> list[Kernel]:
        """Kernels built from the kernel group that take the policy's lengthscales when the
        first batch sets them (``kernel.lengthscale=auto``; the base's: the bonus's, unless
        ``exploration.lengthscale`` sets its own)."""
        if self.bonus is not None and self.cfg.exploration.lengthscale is None:
            return [self.bonus.kernel]
        return []

    def add_bonus(
        self, transitions: TensorDictBase, counted: Tensor | None = None
    ) -> dict[str, float]:
        """Add to each transition's ``("next", "reward")`` the exploration bonus of its next
        state (in the policy's features), in place, then count the visits (where ``counted``
        [N] is true over the flattened transitions; all by default); returns the counted
        transitions' mean bonus."""
        assert self.bonus is not None
        policy = policy_of(self.actor)
        obs = transitions["next", "observation"]
        z = policy.features(obs.reshape(-1, obs.shape[-1]).to(policy.function.centres.dtype))
        r_int = self.bonus(z)
        reward = transitions["next", "reward"]
        transitions["next", "reward"] = reward + r_int.reshape(reward.shape).to(reward.dtype)
        counted_r = r_int if counted is None else r_int[counted]
        self.bonus.update_(z if counted is None else z[counted])
        return {"train/bonus_mean": float(counted_r.mean()) if counted_r.numel() else 0.0}

    def fit(self, observations: Tensor, first: bool) -> None:
        """Fit what the config leaves to data (``kernel_rl.run.fitting``) from a collected
        batch's observations [B, T, d] (``first``: the run's first batch), before ``update``:
        the normalisers' dimensions left to data, once, and with ``kernel.lengthscale=auto`` the
        lengthscales, at the first batch. A learner that fits from other data overrides it."""
        fit_normalizers([self.actor, *self.modules().values()], observations)
        if first and self.cfg.kernel.get("lengthscale") == AUTO:
            fit_lengthscales(
                self.actor, self.kernels_like_policy(), self.cfg.algorithm.basis_size, observations
            )

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        """Learn from ``batch`` [B, T] (collected at ``iteration``); returns ``train/*``
        metrics. Raises ``FloatingPointError`` with f unchanged on a non-finite update."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint holds of the learner (beyond the policy): plain values, tensors and
        TensorDicts."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore ``state_dict``'s output (the config's hyperparameters are kept)."""


class FunctionalLearner(Learner):
    """A learner that steps f with a ``FunctionalOptimizer`` (``self.optimizer``), built from
    the ``FunctionalConfig`` keys and the ``compression`` group, with its own generator seeded
    from the run's seed. Subclasses say what produces their gradients and which optional
    fields those hold (``gradient_producer``, ``provides``)."""

    Config = FunctionalConfig
    uses: ClassVar[tuple[str, ...]] = ("compression",)
    gradient_producer: ClassVar[str] = "its loss"
    provides: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        self.optimizer: FunctionalOptimizer = make_optimizer(
            cfg, actor, torch.Generator().manual_seed(cfg.seed)
        )
        self.optimizer.check(self.provides, self.gradient_producer)

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        """The base's, then: the strategies build, and need no gradient field the producer
        lacks; the basis is known, and solves the direction."""
        super().check(cfg, shape)
        a = cfg.algorithm
        direction, _ = build_strategies(cfg, cls.provides, cls.gradient_producer)
        choices("algorithm.basis", a.basis, BASES.names())
        basis = make_basis(a.basis, a.basis_size)
        if basis.own_centres and not direction.identity_on_samples:
            raise ValueError(
                f"algorithm.direction={direction.name} is solved on a basis: algorithm.basis="
                f"{a.basis} is g's own centres; use algorithm.basis=batch, grid or auto"
            )
        cls._check_sizes(cfg, shape.observation_dim, basis)

    @classmethod
    def updates_per_batch(cls, cfg: DictConfig) -> int:
        """Functional steps taken on each collected batch, each adding kernels (one)."""
        return 1

    @classmethod
    def _check_sizes(cls, cfg: DictConfig, d: int, basis: Basis) -> None:
        """Refuse sizes the run cannot honour, now that the observation size d is known: a grid
        basis beyond d = 3 or below its 2^d minimum; with ``compression=none``, a policy
        capacity below the kernels the iterations add (f keeps every one)."""
        a, p = cfg.algorithm, cfg.policy
        grid = basis.is_grid(d)
        if grid and d > GRID_MAX_DIM:
            raise ValueError(
                f"algorithm.basis={a.basis} with a {d}-dimensional observation: a grid fills "
                f"d <= {GRID_MAX_DIM}; use algorithm.basis=batch (or auto, which picks it)"
            )
        if grid and a.basis_size < 2**d:
            raise ValueError(
                f"algorithm.basis_size={a.basis_size}: a grid basis in d={d} has at least 2 "
                f"points per dimension, {2**d} in all"
            )
        if COMPRESSORS.chosen(cfg.compression.name):
            return
        if grid:  # the same centres every iteration
            added, total = "the grid's", cast(GridBasis, basis).points_per_dim(d) ** d
            hint = ""
        else:
            frames, epochs = cls.frames_per_batch(cfg), cls.updates_per_batch(cfg)
            per_step = frames if basis.own_centres else min(a.basis_size, frames)
            added = f"{a.iterations} iterations x {epochs} epochs x {per_step}"
            total = a.iterations * epochs * per_step
            hint = " (or a grid basis, whose centres stay put, for d <= 3)"
        if total > p.capacity:
            raise ValueError(
                f"compression=none keeps every kernel: {added} kernels = {total} exceed "
                f"policy.capacity={p.capacity}; raise policy.capacity, or use "
                f"compression=random | greedy{hint}"
            )

    def state_dict(self) -> dict[str, Any]:
        return {"functional": self.optimizer.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.optimizer.load_state_dict(state["functional"])
