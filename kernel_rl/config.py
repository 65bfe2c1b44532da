"""Structured configs of a training run, registered in Hydra's ConfigStore.

Each dataclass is the schema of one config group (``configs/<group>/*.yaml`` fill it in); OmegaConf
rejects a wrong type with the key's name, and ``validate`` rejects out-of-range values, before any
training starts. The same dataclasses build a run from Python without Hydra:
``run(OmegaConf.structured(TrainConfig(...)))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.utils import get_class, instantiate
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from kernel_rl.kernel_sum.tree import tree_supports
from kernel_rl.kernels import Kernel

__all__ = [
    "EnvConfig",
    "PolicyConfig",
    "AlgorithmConfig",
    "CriticConfig",
    "CompressionConfig",
    "CollectorConfig",
    "LoggerConfig",
    "EvalConfig",
    "TrainConfig",
    "EvaluateConfig",
    "CONFIG_DIR",
    "compose_config",
    "validate",
    "register_configs",
]


@dataclass
class EnvConfig:
    """``name``: ``mountain_car``, ``portfolio`` or a gymnasium id; ``options``: the env's kwargs
    for training; ``eval_name`` / ``eval_options``: another env and option overrides for
    evaluation; ``max_steps``: the steps per env copy in each collected batch (and the episode
    limit of Mountain Car)."""

    name: str = MISSING
    eval_name: str | None = None
    batch_size: int = 32
    max_steps: int = 400
    options: dict[str, Any] = field(default_factory=dict)
    eval_options: dict[str, Any] = field(default_factory=dict)


def kernel_schema() -> dict[str, Any]:
    """The kernel group is open (each kernel class takes its own arguments): ``_target_`` names a
    ``kernel_rl.kernels.Kernel`` subclass, Hydra's ``instantiate`` passes the other keys to it
    (``lengthscale`` in normalised observation units). Defaults live in ``configs/kernel/*.yaml``;
    this one (rbf.yaml's) serves configs built in Python."""
    return {"_target_": "kernel_rl.kernels.RBFKernel", "lengthscale": 0.1}


@dataclass
class PolicyConfig:
    """``head``: auto | sigmoid | softmax | gaussian; ``normalize``: bounds | none;
    ``parametric_hidden``: hidden sizes of an MLP added to f (empty: none); ``backend``:
    dense | tree | auto kernel sums, ``atol`` the tree's tolerance (per unit of sum |a_i|);
    ``mean_bound``: the Gaussian head's pre-tanh mean is c tanh(f / c) (null: f)."""

    head: str = "auto"
    capacity: int = 2000
    normalize: str = "bounds"
    init_log_std: float = 0.0
    mean_bound: float | None = 3.0
    parametric_hidden: list[int] = field(default_factory=list)
    parametric_lr: float = 1e-3
    backend: str = "dense"
    atol: float = 1e-4


@dataclass
class AlgorithmConfig:
    """``name``: batch (§3) | online (Algorithm 1). ``returns``: total | discounted_reward_to_go |
    reward_to_go. ``episodes``: first (each collector row's first episode) | all (every complete
    episode, and with a critic the truncated tail too). ``direction``: vanilla | natural;
    ``basis``: samples (g itself, O(N^2)) | batch (``basis_size`` random visited points) | grid |
    auto (grid for d <= 3);
    ``step``: constant | decay | norm | norm_decay | kl (``max_kl``)."""

    name: str = "batch"
    iterations: int = 30
    gamma: float = 0.99
    returns: str = "reward_to_go"
    baseline: str = "mean"
    episodes: str = "all"
    normalize_advantage: bool = False
    entropy_coef: float = 0.0
    direction: str = "vanilla"
    basis: str = "samples"
    basis_size: int = 500
    fisher_regularization: float = 1e-3
    fisher_samples: int | None = None
    step: str = "norm"
    max_kl: float = 0.1
    eta: float = 1.0
    delta: float = 5.0
    decay_steps: float = 10.0
    decay_power: float = 1.0
    regularization: float = 0.0
    reuse_batches: int = 0
    importance: str = "self_normalized"
    importance_clip: float = 10.0
    beta: float = 0.95
    update_every: int = 50


@dataclass
class CriticConfig:
    """``name``: none | mlp | kernel. ``advantage``: mc | gae. The kernel critic uses the kernel
    group's kernel (``lengthscale``: its own lengthscale, None: the kernel's). ``sweeps``: fitted
    TD(lambda) rounds per iteration (targets recomputed with the refitted critic); the MLP takes up
    to ``updates`` Adam steps per round, stopping when its loss stops falling."""

    name: str = "none"
    advantage: str = "mc"
    gae_lambda: float = 0.95
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    lr: float = 1e-3
    updates: int = 5
    ridge: float = 1e-4
    budget: int = 500
    lengthscale: float | None = None
    sweeps: int = 1
    max_samples: int | None = None


@dataclass
class CompressionConfig:
    """``name``: none | random | greedy; ``budget``: most kernels in the policy."""

    name: str = "random"
    budget: int = 1500
    tol: float = 0.0
    eps: float = 1e-8


@dataclass
class CollectorConfig:
    """``name``: sync (torchrl ``Collector``) | multi_sync (``MultiSyncCollector``)."""

    name: str = "sync"
    num_workers: int = 2


@dataclass
class LoggerConfig:
    """``name``: csv | tensorboard."""

    name: str = "csv"
    progress: bool = True


@dataclass
class EvalConfig:
    episodes: int = 10
    every: int = 5
    greedy: bool = True
    stochastic: bool = False
    seed: int = 12345
    stop_near_optimal: bool = False


@dataclass
class TrainConfig:
    seed: int = 0
    device: str = "cpu"
    run_dir: str | None = None
    resume: str | None = None
    checkpoint_every: int = 10
    plots: bool = True
    env: EnvConfig = field(default_factory=EnvConfig)
    kernel: Any = field(default_factory=kernel_schema)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    compression: CompressionConfig = field(default_factory=CompressionConfig)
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


def _positive(key: str, value: Any, strict: bool = True) -> None:
    if value is None or (value <= 0 if strict else value < 0):
        raise ValueError(f"{key} must be {'>' if strict else '>='} 0, got {value!r}")


def _kernel(k: DictConfig) -> Kernel:
    """The kernel group's kernel, or a ValueError naming the key at fault."""
    target = k.get("_target_")
    try:
        cls = get_class(str(target))
    except Exception as err:
        raise ValueError(f"kernel._target_={target!r} does not name an importable class") from err
    if not (isinstance(cls, type) and issubclass(cls, Kernel)):
        raise ValueError(f"kernel._target_={target!r} is not a kernel_rl.kernels.Kernel")
    if "lengthscale" in k:
        ls = list(k.lengthscale) if isinstance(k.lengthscale, ListConfig) else [k.lengthscale]
        for v in ls:
            if not isinstance(v, int | float) or isinstance(v, bool) or not v > 0:
                raise ValueError(
                    f"kernel.lengthscale must be a positive number or list of them, "
                    f"got {k.lengthscale!r}"
                )
    try:
        return instantiate(k, _convert_="all")
    except Exception as err:  # Hydra wraps the constructor's error
        raise ValueError(f"kernel ({target}): {err}") from err


def validate(cfg: DictConfig) -> DictConfig:
    """Check every value against its schema and range; raises ``ValueError`` naming the key.

    Returns the config merged onto the ``TrainConfig`` schema (so types are checked too).
    """
    try:
        schema = EvaluateConfig if "checkpoint" in cfg else TrainConfig
        cfg = cast(DictConfig, OmegaConf.merge(OmegaConf.structured(schema), cfg))
    except Exception as err:  # omegaconf's ValidationError names the full key
        raise ValueError(f"invalid config: {err}") from err
    a, c, k, p, x = cfg.algorithm, cfg.compression, cfg.kernel, cfg.policy, cfg.critic
    if not str(cfg.device).startswith(("cpu", "cuda")):
        raise ValueError(f"device must be cpu or cuda[:n], got {cfg.device!r}")
    _positive("env.batch_size", cfg.env.batch_size)
    _positive("env.max_steps", cfg.env.max_steps)
    kernel = _kernel(k)
    _choices("policy.head", p.head, ("auto", "sigmoid", "softmax", "gaussian"))
    _choices("policy.normalize", p.normalize, ("bounds", "none"))
    _positive("policy.capacity", p.capacity)
    _positive("policy.parametric_lr", p.parametric_lr)
    _choices("policy.backend", p.backend, ("dense", "tree", "auto"))
    _positive("policy.atol", p.atol, strict=False)
    if p.backend == "tree" and not tree_supports(kernel):
        raise ValueError(f"policy.backend=tree cannot sum {kernel!r} (no compiled profile)")
    _choices("algorithm.name", a.name, ("batch", "online"))
    _positive("algorithm.iterations", a.iterations)
    if not 0 <= a.gamma <= 1:
        raise ValueError(f"algorithm.gamma must be in [0, 1], got {a.gamma}")
    _choices("algorithm.returns", a.returns, ("total", "discounted_reward_to_go", "reward_to_go"))
    _choices("algorithm.baseline", a.baseline, ("none", "mean", "critic"))
    _choices("algorithm.episodes", a.episodes, ("first", "all"))
    _choices("algorithm.direction", a.direction, ("vanilla", "natural"))
    _choices("algorithm.basis", a.basis, ("samples", "batch", "grid", "auto"))
    _choices("algorithm.step", a.step, ("constant", "decay", "norm", "norm_decay", "kl"))
    if a.direction == "natural" and a.basis == "samples":
        raise ValueError("algorithm.direction=natural needs algorithm.basis=batch or grid")
    if a.name == "online" and (a.direction == "natural" or a.step == "kl"):
        raise ValueError("algorithm=online supports direction=vanilla with a non-kl step only")
    for key in (
        "eta", "delta", "decay_steps", "importance_clip", "update_every", "basis_size",
        "max_kl", "fisher_regularization",
    ):  # fmt: skip
        _positive(f"algorithm.{key}", a[key])
    for key in ("regularization", "reuse_batches", "entropy_coef", "decay_power"):
        _positive(f"algorithm.{key}", a[key], strict=False)
    _choices("algorithm.importance", a.importance, ("none", "plain", "clip", "self_normalized"))
    if not 0 <= a.beta < 1:
        raise ValueError(f"algorithm.beta must be in [0, 1), got {a.beta}")
    _choices("critic.name", x.name, ("none", "mlp", "kernel"))
    _choices("critic.advantage", x.advantage, ("mc", "gae"))
    if (a.baseline == "critic") != (x.name != "none"):
        raise ValueError("algorithm.baseline=critic and critic.name (mlp | kernel) go together")
    for key in ("lr", "updates", "ridge", "budget", "sweeps"):
        _positive(f"critic.{key}", x[key])
    for key, value in (
        ("critic.lengthscale", x.lengthscale),
        ("policy.mean_bound", p.mean_bound),
        ("critic.max_samples", x.max_samples),
        ("algorithm.fisher_samples", a.fisher_samples),
    ):
        if value is not None:
            _positive(key, value)
    _choices("compression.name", c.name, ("none", "random", "greedy"))
    _positive("compression.budget", c.budget)
    if c.name != "none" and c.budget > p.capacity:
        raise ValueError(f"compression.budget={c.budget} exceeds policy.capacity={p.capacity}")
    if not 0 <= c.tol < 1:
        raise ValueError(f"compression.tol must be in [0, 1), got {c.tol}")
    _positive("compression.eps", c.eps, strict=False)
    _choices("collector.name", cfg.collector.name, ("sync", "multi_sync"))
    _positive("collector.num_workers", cfg.collector.num_workers)
    _choices("logger.name", cfg.logger.name, ("csv", "tensorboard"))
    _positive("eval.episodes", cfg.eval.episodes)
    _positive("eval.every", cfg.eval.every)
    _positive("checkpoint_every", cfg.checkpoint_every)
    return cfg


CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def compose_config(overrides: Sequence[str] = (), name: str = "train") -> DictConfig:
    """The config ``name`` of ``configs/`` with command-line style ``overrides``, composed
    outside a Hydra app (tests, benchmarks, notebooks); ``run(compose_config([...]))`` trains."""
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(name, overrides=list(overrides))


def register_configs() -> None:
    """Register the schemas ``train_schema`` and ``evaluate_schema`` (first in the root configs)."""
    ConfigStore.instance().store(name="train_schema", node=TrainConfig)
    ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)
