"""Structured configs of a training run, registered in Hydra's ConfigStore.

Each dataclass is the schema of one config group (``configs/<group>/*.yaml`` fill it in); OmegaConf
rejects a wrong type with the key's name, and ``validate`` rejects out-of-range values, before any
training starts. The same dataclasses build a run from Python without Hydra:
``run(OmegaConf.structured(TrainConfig(...)))``.
"""

from __future__ import annotations

import difflib
import importlib.util
import inspect
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, cast

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.experimental.callback import Callback
from hydra.utils import get_class, instantiate
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from kernel_rl.envs import check_env, env_exists, evaluation_options, unknown_env, with_horizon
from kernel_rl.objectives.advantage import BASELINES, RETURNS
from kernel_rl.objectives.critic import CRITICS
from kernel_rl.objectives.reinforce import IMPORTANCE
from kernel_rl.optim import BASES, DIRECTIONS, STEP_RULES, Basis, Direction, StepRule, make_basis
from kernel_rl.optim.bases import GRID_MAX_DIM, GridBasis
from kernel_rl.rkhs.kernel_sum.tree import tree_supports
from kernel_rl.rkhs.kernels import Kernel, StationaryKernel, has_random_features
from kernel_rl.run.evaluation import OBJECTIVES
from kernel_rl.run.learners import LEARNERS
from kernel_rl.run.resources import check_device, check_memory

__all__ = [
    "EnvConfig",
    "PolicyConfig",
    "AlgorithmConfig",
    "CriticConfig",
    "CompressionConfig",
    "ExplorationConfig",
    "CollectorConfig",
    "LoggerConfig",
    "EvalConfig",
    "TrainConfig",
    "EvaluateConfig",
    "CONFIG_DIR",
    "compose_config",
    "validate",
    "register_configs",
    "SweepCheck",
    "check_plugins",
]


@dataclass
class EnvConfig:
    """``name``: ``mountain_car``, ``portfolio`` or a gymnasium id; ``options``: the env's kwargs
    for training; ``eval_name`` / ``eval_options``: another env and option overrides for
    evaluation; ``max_steps``: the steps per env copy in each collected batch, and the episode
    limit of a project env (unless its ``options.max_steps`` sets another).

    An env group option (``configs/env/*.yaml``) replaces the env as a whole: the schema Hydra
    composes on has no env defaults (``EnvConfig()``), while ``TrainConfig()`` holds the default
    run's env (``mountain_car_env``)."""

    name: str = MISSING
    eval_name: str | None = None
    batch_size: int = 32
    max_steps: int = 400
    options: dict[str, Any] = field(default_factory=dict)
    eval_options: dict[str, Any] = field(default_factory=dict)


def mountain_car_env() -> EnvConfig:
    """The default run's env: ``configs/env/mountain_car.yaml``."""
    return EnvConfig(
        name="mountain_car",
        batch_size=256,
        max_steps=400,
        options={
            "num_actions": 2, "shaping": 0.0, "shaping_gamma": "${algorithm.gamma}",
            "start": "mixed", "back": "penalty", "reward": "paper",
        },
        eval_options={"start": "fixed"},
    )  # fmt: skip


def kernel_schema() -> dict[str, Any]:
    """The kernel group is open (each kernel class takes its own arguments): ``_target_`` names a
    ``kernel_rl.rkhs.kernels.Kernel`` subclass, Hydra's ``instantiate`` passes the other keys to it
    (``lengthscale`` in normalised observation units, or ``fill``): ``configs/kernel/rbf.yaml``."""
    return {"_target_": "kernel_rl.rkhs.kernels.RBFKernel", "lengthscale": "fill"}


def step_schema() -> dict[str, Any]:
    """``algorithm.step``: a ``StepRule`` by ``_target_`` (``configs/algorithm/step/kl.yaml``)."""
    return {"_target_": "kernel_rl.optim.KLStep", "max_kl": 0.2, "at_basis": False}


def direction_schema() -> dict[str, Any]:
    """``algorithm.direction``: a ``Direction`` by ``_target_``
    (``configs/algorithm/direction/natural.yaml``)."""
    return {
        "_target_": "kernel_rl.optim.NaturalDirection",
        "fisher_regularization": 1e-3,
        "fisher_samples": None,
    }


@dataclass
class PolicyConfig:
    """``head``: auto | sigmoid | softmax | gaussian; ``normalize``: bounds (the observation box
    onto [-1, 1]^d, unbounded dimensions raw) | auto (the same, unbounded dimensions from the
    first batch's statistics: ``ObservationNormalizer.fit_``) | none;
    ``parametric_hidden``: hidden sizes of an MLP added to f (empty: none); ``backend``:
    dense | tree | grid | auto kernel sums, within ``atol`` per unit of sum |a_i|, ``tol`` in
    f's own units, or a relative RMS error ``rtol`` met on the data (one of them; see
    ``RKHSFunction``);
    ``mean_bound``: the Gaussian head's pre-tanh mean is c tanh(f / c) (null: f);
    ``noise``: white (each step's sampling noise afresh) | function (state-dependent: a random
    function of the state per env copy and batch, ``kernel_rl.noise.FunctionNoise``, of
    ``noise_features`` random Fourier features, of lengthscale ``noise_lengthscale`` in
    normalised units (null: the kernel's), a share ``noise_correlation`` of each step's noise
    variance, the rest white)."""

    head: str = "auto"
    capacity: int = 2000
    normalize: str = "bounds"
    init_log_std: float = 0.0
    mean_bound: float | None = 3.0
    parametric_hidden: list[int] = field(default_factory=list)
    parametric_lr: float = 1e-3
    backend: str = "dense"
    atol: float = 1e-4
    tol: float = 0.0
    rtol: float = 0.0
    noise: str = "white"
    noise_features: int = 256
    noise_lengthscale: float | None = None
    noise_correlation: float = 1.0


@dataclass
class AlgorithmConfig:
    """``name``: batch (§3) | online (Algorithm 1). ``returns``: total | discounted_reward_to_go |
    reward_to_go. ``episodes``: first (each collector row's first episode) | all (every complete
    episode, and with a critic the truncated tail too). ``direction``: a ``Direction``
    (``algorithm/direction=vanilla | natural``); ``basis``: a registered ``Basis`` name (samples:
    g itself, O(N^2) | batch: ``basis_size`` random visited points | landmarks: k-means++
    seeding of the visited points | grid | auto: grid for d <= 3); ``step``: a ``StepRule``
    (``algorithm/step=<name>``, its arguments under ``algorithm.step``); ``reject_worse``:
    undo a step after which the batch's return fell by more than one standard error. ``epochs``: trust-region steps per batch (the function-space
    analogue of PPO's epochs: each after the first re-solves the direction on the batch with
    per-step importance ratios, within the step's radius and, from the policy the batch's first
    step started from, within ``max_total_kl``; needs a KL step and ``importance=per_step``).
    ``trace_decay``: the online algorithm's eligibility decay."""

    name: str = "batch"
    iterations: int = 8
    gamma: float = 0.98
    returns: str = "reward_to_go"
    baseline: str = "critic"
    episodes: str = "all"
    normalize_advantage: bool = False
    entropy_coef: float = 0.0
    direction: Any = field(default_factory=direction_schema)
    basis: str = "auto"
    basis_size: int = 625
    step: Any = field(default_factory=step_schema)
    reject_worse: bool = True
    regularization: float = 0.0
    reuse_batches: int = 0
    importance: str = "self_normalized"
    importance_clip: float = 10.0
    epochs: int = 1
    max_total_kl: float = 1.0
    trace_decay: float = 0.95
    update_every: int = 50


@dataclass
class CriticConfig:
    """``name``: none | mlp | kernel. ``advantage``: mc | gae. The kernel critic uses the kernel
    group's kernel (``lengthscale``: its own lengthscale, None: the kernel's). ``sweeps``: fitted
    TD(lambda) rounds per iteration (targets recomputed with the refitted critic), on the batch and
    the last ``stored_batches`` stored ones; the MLP takes up
    to ``updates`` Adam steps per round, stopping when its loss stops falling. ``basis``: the
    kernel critic's basis: ``fresh`` (each round draws ``budget`` random samples), ``shared``
    (the rounds share one such draw and one factored Gram: later rounds cost O(N B), not
    O(N B^2)) or ``policy`` (the rounds share the policy's basis and the iteration's design,
    which the direction reuses: ``budget`` is then the basis's size)."""

    name: str = "kernel"
    advantage: str = "gae"
    gae_lambda: float = 0.95
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    lr: float = 1e-3
    updates: int = 5
    ridge: float = 1e-4
    budget: int = 625
    lengthscale: float | None = None
    sweeps: int = 3
    stored_batches: int = 0
    basis: str = "fresh"
    max_samples: int | None = None


@dataclass
class CompressionConfig:
    """``name``: none | random | greedy; ``budget``: most kernels in the policy."""

    name: str = "random"
    budget: int = 1500
    tol: float = 0.0
    eps: float = 1e-8


@dataclass
class ExplorationConfig:
    """``name``: none | density (``kernel_rl.objectives.exploration.DensityBonus``: the
    intrinsic reward ``scale`` / sqrt(1 + n(y)) of a state's pseudo-count n(y) from the kernel
    density of ``memory`` kept visited states; training rewards only). ``lengthscale``: its
    kernel's (the kernel group's kernel), None: the policy's."""

    name: str = "none"
    scale: float = 0.1
    memory: int = 2048
    lengthscale: float | None = None


@dataclass
class CollectorConfig:
    """``name``: sync (torchrl ``Collector``) | multi_sync (``MultiSyncCollector``, one process
    per worker) | ray (``RayCollector``: ``num_workers`` remote collectors of ``env.batch_size``
    copies each, on the Ray instance at ``ray_address``, or a local one of ``ray_num_cpus`` CPUs
    when null; each collector reserves ``cpus_per_worker`` CPUs and uses as many torch threads)."""

    name: str = "sync"
    num_workers: int = 2
    ray_address: str | None = None
    ray_num_cpus: int | None = None
    cpus_per_worker: int = 1


@dataclass
class LoggerConfig:
    """``name``: csv | tensorboard | mlflow (torchrl's ``MLFlowLogger``: the run's metrics, its
    resolved config as params, checkpoint, summary and PNGs as artifacts, in the experiment
    ``experiment`` of the tracking store ``tracking_uri``, by default
    ``sqlite:///<run dir>/mlflow.db``)."""

    name: str = "csv"
    progress: bool = True
    tracking_uri: str | None = None
    experiment: str = "kernel_rl"


@dataclass
class EvalConfig:
    episodes: int = 10
    every: int = 5
    greedy: bool = True
    stochastic: bool = False
    seed: int = 12345
    stop_near_optimal: bool = False
    objective: str = "return"  # the metric run() returns (a sweeper's objective): OBJECTIVES
    gamma: float | None = None  # the discount of the discounted return (None: algorithm.gamma)


@dataclass
class TrainConfig:
    seed: int = 0
    device: str = "cpu"
    run_dir: str | None = None
    resume: str | None = None
    resume_allow_changes: bool = False
    threads: int | None = None  # torch threads; None: all cores, or their share per parallel job
    checkpoint_every: int = 10
    plots: bool = True
    env: EnvConfig = field(default_factory=mountain_car_env)
    kernel: Any = field(default_factory=kernel_schema)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


@dataclass
class EvaluateConfig(TrainConfig):
    """``python -m kernel_rl.evaluate checkpoint=PATH env=NAME``."""

    checkpoint: str = MISSING


def _choices(key: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"{key} must be one of {list(allowed)}, got {value!r}")


INF = math.inf
#: normalised observation units: below this a kernel sees only its own centre (and x / l overflows)
LENGTHSCALE_RANGE = (1e-6, 1e6)
#: ``kernel.lengthscale: fill``: 1.25 times the spacing of ``algorithm.basis_size`` points filling
#: the normalised box [-1, 1]^d, i.e. 2.5 / basis_size^(1/d) (0.1 for d = 2 and 625 points).
FILL = "fill"
#: ``kernel.lengthscale: auto``: per dimension (ARD), the ``fill`` lengthscale times the first
#: batch's spread there (``kernel_rl.run.loop.fit_lengthscales``)
AUTO = "auto"


#: the kernel critic's bases (``critic.basis``)
CRITIC_BASES = ("fresh", "shared", "policy")


def fill_lengthscale(basis_size: int, d: int) -> float:
    """The ``fill`` lengthscale for a basis of ``basis_size`` kernels in d dimensions: wide
    enough that neighbouring kernels of a basis spread over the box overlap, whatever d."""
    return 2.5 / basis_size ** (1 / d)


#: the allowed range of every numeric key, (low, high, low included, high included); keys whose
#: value may be null are checked only when set. Every number is also checked to be finite. Sizes
#: are capped far above any run this machine class can hold, so that a typo (1e12 envs) fails
#: here and not in an allocation.
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "seed": (0, 2**31 - 1, True, True),
    "checkpoint_every": (0, 1e9, False, True),
    "threads": (0, 4096, False, True),
    "env.batch_size": (0, 2**20, False, True),
    "env.max_steps": (0, 1e7, False, True),
    "policy.capacity": (0, 1e8, False, True),
    "policy.init_log_std": (-20, 5, True, True),
    "policy.mean_bound": (0, 100, False, True),
    "policy.parametric_lr": (0, INF, False, False),
    "policy.atol": (0, 1, True, False),
    "policy.tol": (0, INF, True, False),
    "policy.rtol": (0, 1, True, False),
    "policy.noise_features": (0, 1e6, False, True),
    "policy.noise_lengthscale": (*LENGTHSCALE_RANGE, True, True),
    "policy.noise_correlation": (0, 1, False, True),
    "algorithm.iterations": (0, 1e9, False, True),
    "algorithm.gamma": (0, 1, True, True),
    "algorithm.entropy_coef": (0, INF, True, False),
    "algorithm.basis_size": (0, 1e6, False, True),
    "algorithm.regularization": (0, INF, True, False),
    "algorithm.reuse_batches": (0, 1000, True, True),
    "algorithm.importance_clip": (0, INF, False, False),
    "algorithm.epochs": (1, 1000, True, True),
    "algorithm.max_total_kl": (0, INF, False, False),
    "algorithm.trace_decay": (0, 1, True, False),
    "algorithm.update_every": (0, 1e9, False, True),
    "critic.gae_lambda": (0, 1, True, True),
    "critic.lr": (0, INF, False, False),
    "critic.updates": (0, 1e6, False, True),
    "critic.ridge": (0, INF, False, False),
    "critic.budget": (0, 1e6, False, True),
    "critic.lengthscale": (*LENGTHSCALE_RANGE, True, True),
    "critic.sweeps": (0, 100, False, True),
    "critic.stored_batches": (0, 1000, True, True),
    "critic.max_samples": (0, 1e9, False, True),
    "compression.budget": (0, 1e8, False, True),
    "exploration.scale": (0, INF, False, False),
    "exploration.memory": (0, 1e7, False, True),
    "exploration.lengthscale": (*LENGTHSCALE_RANGE, True, True),
    "compression.tol": (0, 1, True, False),
    "compression.eps": (0, INF, True, False),
    "collector.num_workers": (0, 256, False, True),
    "collector.ray_num_cpus": (0, 4096, False, True),
    "collector.cpus_per_worker": (0, 4096, False, True),
    "eval.episodes": (0, 1e6, False, True),
    "eval.every": (0, 1e9, False, True),
    "eval.seed": (0, 2**31 - 1, True, True),
    "eval.gamma": (0, 1, True, True),
}


def _range_text(lo: float, hi: float, lo_in: bool, hi_in: bool) -> str:
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def _in_range(key: str, value: Any, lo: float, hi: float, lo_in: bool, hi_in: bool) -> None:
    text = _range_text(lo, hi, lo_in, hi_in)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{key} must be a number in {text}, got {value!r}")
    ok = (
        math.isfinite(value)
        and (value >= lo if lo_in else value > lo)
        and (value <= hi if hi_in else value < hi)
    )
    if not ok:
        raise ValueError(f"{key} must be finite and in {text}, got {value!r}")


def _unknown_keys(cfg: DictConfig, schema: DictConfig, prefix: str = "") -> None:
    """ValueError naming a key that no schema declares (e.g. a typo added with ``+``), with the
    closest declared names; open nodes (``kernel``, ``env.options``) take any key."""
    declared = [str(k) for k in schema.keys()]
    for key in map(str, cfg.keys()):
        path = f"{prefix}{key}"
        if key not in declared:  # (``in schema`` is False for a MISSING value)
            close = difflib.get_close_matches(key, declared, n=3)
            hint = f" (did you mean {', '.join(prefix + str(c) for c in close)}?)" if close else ""
            raise ValueError(f"unknown config key {path}{hint}")
        sub, node = schema._get_node(key), cfg._get_node(key)
        if (
            isinstance(sub, DictConfig)
            and isinstance(node, DictConfig)
            and is_dataclass(OmegaConf.get_type(sub))
        ):
            _unknown_keys(node, sub, f"{path}.")


def _finite_leaves(node: Any, prefix: str = "") -> None:
    """Every float in a plain container (free-form env options included) is finite."""
    if isinstance(node, dict):
        for key, value in node.items():
            _finite_leaves(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            _finite_leaves(value, f"{prefix}[{i}]")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ValueError(f"{prefix} must be finite, got {node!r}")


def _kernel(k: DictConfig) -> Kernel:
    """The kernel group's kernel, or a ValueError naming the key at fault."""
    target = k.get("_target_")
    try:
        cls = get_class(str(target))
    except Exception as err:
        raise ValueError(f"kernel._target_={target!r} does not name an importable class") from err
    if not (isinstance(cls, type) and issubclass(cls, Kernel)):
        raise ValueError(f"kernel._target_={target!r} is not a kernel_rl.rkhs.kernels.Kernel")
    if k.get("lengthscale") in (FILL, AUTO):  # resolved once d is known (builders.make_kernel)
        k = cast(DictConfig, OmegaConf.merge(k, {"lengthscale": 1.0}))
    if "lengthscale" in k:
        ls = list(k.lengthscale) if isinstance(k.lengthscale, ListConfig) else [k.lengthscale]
        lo, hi = LENGTHSCALE_RANGE
        for v in ls:
            ok = isinstance(v, int | float) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(
                    f"kernel.lengthscale must be a number or a list of numbers in [{lo:g}, {hi:g}] "
                    f"(normalised observation units), got {k.lengthscale!r}"
                )
    try:
        return instantiate(k, _convert_="all")
    except Exception as err:  # Hydra wraps the constructor's error
        raise ValueError(f"kernel ({target}): {err}") from err


def validate(cfg: DictConfig) -> DictConfig:
    """Check every value against its schema and range; raises ``ValueError`` naming the key.

    Returns the config merged onto the ``TrainConfig`` schema (so types are checked too). Checks
    run before any env or policy is built: numbers are finite and in ``RANGES``, choices are
    known, the env names exist, and combinations the code cannot honour are refused.
    """
    if "shared_basis" in (cfg.get("critic") or {}):
        raise ValueError(
            "critic.shared_basis is now critic.basis: shared_basis=true is critic.basis=shared, "
            "false is critic.basis=fresh (and critic.basis=policy shares the policy's design)"
        )
    try:
        structured = schema(EvaluateConfig if "checkpoint" in cfg else TrainConfig)
        _unknown_keys(cfg, structured)
        cfg = cast(DictConfig, OmegaConf.merge(structured, cfg))
    except Exception as err:  # omegaconf's ValidationError names the full key
        raise ValueError(f"invalid config: {err}") from err
    a, c, k, p, x = cfg.algorithm, cfg.compression, cfg.kernel, cfg.policy, cfg.critic
    _finite_leaves(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False))
    for key, bounds in RANGES.items():
        value = OmegaConf.select(cfg, key)
        if value is not None:
            _in_range(key, value, *bounds)
    check_device(str(cfg.device))
    if OmegaConf.is_missing(cfg.env, "name"):
        raise ValueError(
            "env.name is missing: name the env (env=gym env.name=<gymnasium id>, or an env group)"
        )
    for key in ("env.name", "env.eval_name"):
        name = OmegaConf.select(cfg, key)
        if name is not None and not env_exists(name):
            raise ValueError(unknown_env(key, name))
    env = cast(dict, OmegaConf.to_container(cfg.env, resolve=True))
    evaluation = env["eval_options"]
    if env["eval_name"] in (None, env["name"]):  # the training env, its options overridden
        evaluation = {**evaluation_options(env["name"], env["options"]), **evaluation}
    eval_name = env["eval_name"] or env["name"]
    d = check_env(
        env["name"],
        with_horizon(env["name"], env["options"], env["max_steps"]),
        eval_name,
        with_horizon(eval_name, evaluation, env["max_steps"]),
    )
    kernel = _kernel(k)
    if k.get("lengthscale") == AUTO and not isinstance(kernel, StationaryKernel):
        raise ValueError(
            f"kernel.lengthscale=auto sets a stationary kernel's lengthscales, not {kernel!r}'s"
        )
    _choices("policy.head", p.head, ("auto", "sigmoid", "softmax", "gaussian"))
    _choices("policy.normalize", p.normalize, ("auto", "bounds", "none"))
    _choices("policy.backend", p.backend, ("dense", "tree", "grid", "auto"))
    _choices("policy.noise", p.noise, ("white", "function"))
    for key, unset in (("noise_lengthscale", None), ("noise_correlation", 1.0)):
        if p[key] != unset and p.noise != "function":
            raise ValueError(
                f"policy.{key}={p[key]} shapes policy.noise=function's functions; with "
                f"policy.noise={p.noise} it would be ignored"
            )
    if p.noise == "function":
        if not has_random_features(kernel):
            raise ValueError(
                f"policy.noise=function draws random Fourier features of a stationary kernel "
                f"(rbf, laplacian, matern), not {kernel!r}"
            )
        if cfg.collector.name != "sync":
            raise ValueError(
                f"policy.noise=function redraws its functions in the learner's process: use "
                f"collector=sync, not collector={cfg.collector.name}"
            )
    if p.backend in ("tree", "grid") and not tree_supports(kernel):
        raise ValueError(f"policy.backend={p.backend} cannot sum {kernel!r} (no compiled profile)")
    if sum(t > 0 for t in (p.atol, p.tol, p.rtol)) > 1:
        raise ValueError(
            f"policy.atol={p.atol}, policy.tol={p.tol} and policy.rtol={p.rtol}: give one "
            "tolerance (set the others to 0)"
        )
    _choices("algorithm.name", a.name, LEARNERS.names())
    _choices("algorithm.returns", a.returns, RETURNS)
    _choices("algorithm.baseline", a.baseline, BASELINES)
    _choices("algorithm.episodes", a.episodes, ("first", "all"))
    direction = cast(Direction, _strategy("algorithm.direction", a.direction, DIRECTIONS))
    step = cast(
        StepRule, _strategy("algorithm.step", a.step, STEP_RULES, reject_worse=a.reject_worse)
    )
    _choices("algorithm.basis", a.basis, BASES.names())
    basis = make_basis(a.basis, a.basis_size)
    _choices("algorithm.importance", a.importance, IMPORTANCE)
    if a.epochs > 1 and not (step.needs_fisher and a.importance == "per_step"):
        raise ValueError(
            f"algorithm.epochs={a.epochs} with algorithm.step={step.name}, algorithm.importance="
            f"{a.importance}: the steps after a batch's first are taken within a KL trust region "
            "(algorithm/step=kl or kl_adaptive), on per-step importance ratios (a trajectory's "
            "ratio collapses after one step): set algorithm.importance=per_step"
        )
    if basis.own_centres and not direction.identity_on_samples:
        raise ValueError(
            f"algorithm.direction={direction.name} is solved on a basis: algorithm.basis="
            f"{a.basis} is g's own centres; use algorithm.basis=batch, grid or auto"
        )
    _choices("critic.name", x.name, ("none", *CRITICS))
    _choices("critic.advantage", x.advantage, ("mc", "gae"))
    _choices("critic.basis", x.basis, CRITIC_BASES)
    if x.name == "kernel" and x.basis == "policy" and basis.own_centres:
        raise ValueError(
            f"critic.basis=policy with algorithm.basis={a.basis}: the policy's direction has no "
            "basis of its own there (it is g itself); use critic.basis=fresh or shared, or "
            "algorithm.basis=batch, grid or auto"
        )
    if (a.baseline == "critic") != (x.name != "none"):
        raise ValueError(
            f"algorithm.baseline={a.baseline} with critic={x.name}: algorithm.baseline=critic and "
            "critic.name (mlp | kernel) go together (an experiment that picks another baseline, "
            "e.g. portfolio_paper's reference, needs algorithm.baseline=critic with a critic)"
        )
    LEARNERS.get(a.name).check(cfg, direction, step)
    _choices("compression.name", c.name, ("none", "random", "greedy"))
    _choices("exploration.name", cfg.exploration.name, ("none", "density"))
    if cfg.exploration.name != "none" and a.name != "batch":
        raise ValueError(
            f"exploration={cfg.exploration.name} with algorithm={a.name}: the bonus is added to "
            "a collected batch's rewards (algorithm=batch)"
        )
    if c.name != "none" and c.budget > p.capacity:
        raise ValueError(f"compression.budget={c.budget} exceeds policy.capacity={p.capacity}")
    _choices("collector.name", cfg.collector.name, ("sync", "multi_sync", "ray"))
    if cfg.collector.ray_address is not None and cfg.collector.ray_num_cpus is not None:
        raise ValueError(
            "collector.ray_num_cpus sizes a local Ray instance; with collector.ray_address the "
            "cluster has its own CPUs: leave ray_num_cpus null"
        )
    _choices("logger.name", cfg.logger.name, ("csv", "tensorboard", "mlflow"))
    for key, value, module, extra in (
        ("collector.name", cfg.collector.name, "ray", "distributed"),
        ("logger.name", cfg.logger.name, "mlflow", "distributed"),
        ("logger.name", cfg.logger.name, "tensorboard", "tensorboard"),
    ):
        if value == module and importlib.util.find_spec(module) is None:
            raise ValueError(
                f'{key}={value} needs the {module} package: pip install -e ".[{extra}]"'
            )
    _choices("eval.objective", cfg.eval.objective, OBJECTIVES)
    _sizes(cfg, d, basis)
    return cfg


def schema(cls: type[TrainConfig] = TrainConfig) -> DictConfig:
    """The structured schema a run's config is composed on and checked against: ``cls`` without
    the defaults of the nodes that a group option replaces as a whole (the env, the kernel, the
    step rule and the direction: merged onto another option's node, a default's keys would stay
    behind)."""
    bare = cls(env=EnvConfig(), kernel=MISSING)
    bare.algorithm.step = bare.algorithm.direction = MISSING
    return OmegaConf.structured(bare)


def _strategy(key: str, node: Any, registry: Any, **extra: Any) -> Any:
    """The object a ``_target_`` node builds (``algorithm.step``, ``algorithm.direction``), or a
    ValueError naming ``key``: the node must name a class of ``registry``, and build."""
    names = ", ".join(registry.names())
    group = key.replace(".", "/")
    if not isinstance(node, DictConfig) or "_target_" not in node:
        raise ValueError(
            f"{key}={node!r}: {key} is a config node, chosen with {group}=<name> ({names}), "
            f"its arguments set with {key}.<argument>=..."
        )
    try:
        cls = get_class(str(node._target_))
    except Exception as err:
        raise ValueError(f"{key}._target_={node._target_!r} is not an importable class") from err
    if registry.name_of(cls) not in registry:
        raise ValueError(f"{key}._target_={node._target_!r} is not a {registry.what} ({names})")
    try:
        return instantiate(node, **extra, _convert_="all")
    except Exception as err:  # Hydra wraps the constructor's error
        message = str(err.__cause__ or err)
        unexpected = re.search(r"unexpected keyword argument '(\w+)'", message)
        if unexpected:
            takes = [p for p in inspect.signature(cls).parameters if p not in extra]
            message = (
                f"{key}.{unexpected[1]}: {cls.__name__} takes no argument {unexpected[1]!r} "
                f"(it takes {', '.join(takes)})"
            )
        elif message.split(" ", 1)[0] in node:  # the constructor names its argument first
            message = f"{key}.{message}"
        else:
            message = f"{key} ({node._target_}): {message}"
        raise ValueError(message) from err


#: bytes a collected step costs the learner, in float64 terms, per observation dimension and on
#: top (observation, next observation and the gradient's centres; rewards, flags, log-probs and
#: coefficients), and how many such copies the update holds at once besides the stored batches
BYTES_PER_DIM, BYTES_PER_STEP, WORKING_COPIES = 3 * 8, 16 * 8, 4


def _sizes(cfg: DictConfig, d: int, basis: Basis) -> None:
    """Refuse sizes the run cannot honour, now that the observation size d is known: a grid
    basis beyond d = 3 or below its 2^d minimum; with ``compression=none``, a policy capacity
    below the kernels the iterations add (f keeps every one); a batch (times the stored ones)
    whose estimated memory exceeds half of this machine's."""
    a, p = cfg.algorithm, cfg.policy
    grid = basis.is_grid(d)
    if grid and d > GRID_MAX_DIM:
        raise ValueError(
            f"algorithm.basis={a.basis} with a {d}-dimensional observation: a grid fills "
            f"d <= {GRID_MAX_DIM}; use algorithm.basis=batch (or auto, which picks it)"
        )
    if grid and a.basis_size < 2**d:
        raise ValueError(
            f"algorithm.basis_size={a.basis_size}: a grid basis in d={d} has at least 2 points "
            f"per dimension, {2**d} in all"
        )
    workers = 1 if cfg.collector.name == "sync" else cfg.collector.num_workers
    frames = cfg.env.batch_size * LEARNERS.get(a.name).steps_per_batch(cfg) * workers
    if cfg.compression.name == "none":
        if grid:  # the same centres every iteration
            added, total = "the grid's", cast(GridBasis, basis).points_per_dim(d) ** d
            hint = ""
        else:
            per_step = frames if basis.own_centres else min(a.basis_size, frames)
            added = f"{a.iterations} iterations x {a.epochs} epochs x {per_step}"
            total = a.iterations * a.epochs * per_step
            hint = " (or a grid basis, whose centres stay put, for d <= 3)"
        if total > p.capacity:
            raise ValueError(
                f"compression=none keeps every kernel: {added} kernels = {total} exceed "
                f"policy.capacity={p.capacity}; raise policy.capacity, or use "
                f"compression=random | greedy{hint}"
            )
    kept = max(a.reuse_batches, cfg.critic.stored_batches)
    need = frames * (BYTES_PER_DIM * d + BYTES_PER_STEP) * (kept + 1 + WORKING_COPIES)
    check_memory(
        need,
        f"env.batch_size x steps x workers = {frames} frames per batch (d={d}, with {kept} "
        "stored batches; lower env.batch_size or env.max_steps)",
    )


#: command-line choices that need a Hydra plugin, with the module it installs and the extra
PLUGINS = {
    "hparams_search=": ("hydra_plugins.hydra_optuna_sweeper", "distributed"),
    "hydra/launcher=ray_local": ("hydra_plugins.hydra_ray_launcher", "distributed"),
    "hydra/launcher=slurm": ("hydra_plugins.hydra_submitit_launcher", "distributed"),
}


def check_plugins(argv: Sequence[str]) -> None:
    """ValueError naming the extra to install when a command line picks a Hydra plugin that is
    not installed (Hydra itself would only say that it cannot find the config group option)."""
    for arg in argv:
        for prefix, (module, extra) in PLUGINS.items():
            if arg.lstrip("+~").startswith(prefix) and importlib.util.find_spec(module) is None:
                raise ValueError(
                    f"{arg} needs the {module.split('.')[-1]} Hydra plugin: "
                    f'pip install -e ".[{extra}]"'
                )


class SweepCheck(Callback):
    """Hydra callback (``hydra.callbacks`` in ``configs/train.yaml``): before a multirun
    launches, every job's config is composed and validated, so that a bad value in a later job
    is refused before the first one trains (the process exits with the job's error: Hydra
    would only warn about an exception raised here). Sweeps whose values a sweeper draws (Optuna's
    ``interval``) are left to the sweeper, whose search space the config declares."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra import compose
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parsed = OverridesParser.create().parse_overrides(list(config.hydra.overrides.task))
        if any(o.is_interval_sweep() for o in parsed):
            return
        for num, job in enumerate(BasicSweeper.split_arguments(parsed, None)[0]):
            try:
                validate(compose(config.hydra.job.config_name, overrides=list(job)))
            except Exception as err:  # Hydra turns a callback's Exception into a warning
                raise SystemExit(f"Error: sweep job {num} ({' '.join(job)}): {err}") from None


CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def compose_config(overrides: Sequence[str] = (), name: str = "train") -> DictConfig:
    """The config ``name`` of ``configs/`` with command-line style ``overrides`` (env names
    routed to their group, ``route_env_name``), composed outside a Hydra app (tests, benchmarks,
    notebooks); ``run(compose_config([...]))`` trains."""
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(name, overrides=route_env_name(overrides, name))


def route_env_name(overrides: Sequence[str], name: str = "train") -> list[str]:
    """``overrides`` with ``env=<group>`` put before ``env.name`` where only the name is given:
    the group of ``configs/env`` that names that env (``env.name=CartPole-v1`` -> ``env=cartpole``),
    else ``env=gym``, so that the default group's options (the paper Mountain Car's
    ``num_actions``, ``start``, ...) do not reach another env. Left as given: an env group or an
    experiment chosen, a sweep over names, the default group's own env, a config ``name``
    without an env group."""
    keys = [o.split("=", 1)[0].lstrip("+~") for o in overrides]
    values = [o.split("=", 1)[1] for o, k in zip(overrides, keys, strict=True) if k == "env.name"]
    root = cast(dict, OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / f"{name}.yaml")))
    defaults = root.get("defaults") or []
    default = next((d["env"] for d in defaults if isinstance(d, dict) and "env" in d), None)
    if (default is None or {"env", "experiment"} & set(keys) or len(values) != 1
            or re.search(r"[,()\[\]]", values[0])):  # fmt: skip
        return list(overrides)
    groups = {p.stem: cast(dict, OmegaConf.to_container(OmegaConf.load(p))).get("name")
              for p in sorted((CONFIG_DIR / "env").glob("*.yaml"))}  # fmt: skip
    if groups.get(default) == values[0]:
        return list(overrides)
    group = next((g for g, env in groups.items() if env == values[0]), "gym")
    at = keys.index("env.name")  # beside it: argparse takes no positional after an option
    return [*overrides[:at], f"env={group}", *overrides[at:]]


def register_configs() -> None:
    """Register the schemas ``train_schema`` and ``evaluate_schema`` (first in the root configs)
    and the ``kernel_rl.pid`` resolver (the process id, in the default run directories)."""
    if not OmegaConf.has_resolver("kernel_rl.pid"):
        OmegaConf.register_new_resolver("kernel_rl.pid", os.getpid)
    ConfigStore.instance().store(name="train_schema", node=schema(TrainConfig))
    ConfigStore.instance().store(name="evaluate_schema", node=schema(EvaluateConfig))
