"""The structured configs of a training run: one dataclass per config group.

Each dataclass is the schema of one group (``configs/<group>/*.yaml`` fill it in); OmegaConf
rejects a wrong type with the key's name, and ``kernel_rl.run.validation.validate`` rejects
out-of-range values and combinations, before any training starts. The ``algorithm`` node is the
learner's own: its schema is the learner's ``Config`` (``kernel_rl.run.learners``), checked when
the learner is known. The same dataclasses build a run from Python without Hydra:
``run(OmegaConf.structured(TrainConfig(...)))``. The key tables of docs/configuration.md are
generated from the learners' ``Config`` fields (``kernel_rl.run.knobs``): ``python -m
kernel_rl.run.schemas`` rewrites them.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from kernel_rl.run import knobs
from kernel_rl.run.learners import LEARNERS, BatchConfig, Learner, LearnerConfig

__all__ = [
    "EnvConfig",
    "PolicyConfig",
    "CriticConfig",
    "CompressionConfig",
    "ExplorationConfig",
    "CollectorConfig",
    "LoggerConfig",
    "EvalConfig",
    "SearchConfig",
    "TrainConfig",
    "EvaluateConfig",
    "algorithm_schema",
    "generated",
    "own_learners",
    "schema",
    "write_docs",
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


@dataclass
class PolicyConfig:
    """``head``: auto | sigmoid | softmax | gaussian; ``normalize`` (None: the learner's own
    default, ``Learner.normalize``): bounds (the observation box
    onto [-1, 1]^d, unbounded dimensions raw) | auto (the same, unbounded dimensions from the
    first batch's statistics: ``ObservationNormalizer.fit_``) | none;
    ``state_log_std``: (Gaussian head) the log-std a second RKHS output per action dimension,
    about the learned offset ``init_log_std`` (``KernelPolicy``);
    ``parametric_hidden``: a parametric part added to f: None none, [] a linear map, else an
    MLP's hidden widths; ``backend``:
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
    normalize: str | None = None  # None: the learner's (``Learner.normalize``)
    init_log_std: float = 0.0
    state_log_std: bool = False
    mean_bound: float | None = 3.0
    parametric_hidden: list[int] | None = None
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
    solver: str = "sketch"
    sketch_rows: int = 20_000
    tol: float = 1e-2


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
class SearchConfig:
    """``python -m kernel_rl.run.search``'s node, filled by ``hparams_search=<name>``: optimise
    ``eval.objective`` in ``direction`` (maximize | minimize) over ``n_trials`` finished trials
    of the study ``study_name`` (its journal and the trials' runs in ``dir``; null:
    ``outputs/search/<study_name>``), the TPE sampler seeded by ``seed``, each of ``params`` (a
    key and its range in Hydra's sweep grammar) drawn per trial."""

    direction: str = "maximize"
    study_name: str = "search"
    n_trials: int = 20
    seed: int = 0
    dir: str | None = None
    params: dict[str, str] = field(default_factory=dict)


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
    algorithm: Any = field(default_factory=BatchConfig)  # the learner's Config
    critic: CriticConfig = field(default_factory=CriticConfig)
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    search: SearchConfig | None = None  # hparams_search=<name>: python -m kernel_rl.run.search


@dataclass
class EvaluateConfig(TrainConfig):
    """``python -m kernel_rl.evaluate checkpoint=PATH env=NAME``."""

    checkpoint: str = MISSING


def schema(cls: type[TrainConfig] = TrainConfig) -> DictConfig:
    """The structured schema a run's config is composed on and checked against: ``cls`` without
    the defaults of the nodes that a group option replaces as a whole (the env, the kernel and
    the algorithm, whose schema is its learner's: merged onto another option's node, a default's
    keys would stay behind)."""
    return OmegaConf.structured(cls(env=EnvConfig(), kernel=MISSING, algorithm=MISSING))


def algorithm_schema(learner: type[Learner]) -> DictConfig:
    """The schema of ``algorithm`` for ``learner`` (its ``Config``), without the defaults of the
    nodes a group option replaces as a whole (the step rule and the direction, for a functional
    learner)."""
    config: LearnerConfig = learner.Config()
    for key in ("step", "direction"):
        if hasattr(config, key):
            setattr(config, key, MISSING)
    return OmegaConf.structured(config)


# ------------------------------------------------------- the generated key tables
DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def own_learners() -> list[type[Learner]]:
    """The learners registered from inside ``kernel_rl`` (not an extension's)."""
    classes = [LEARNERS.get(name) for name in LEARNERS.names()]
    return [cls for cls in classes if cls.__module__.startswith("kernel_rl.")]


def generated() -> str:
    """The generated part of docs/configuration.md: each of ``own_learners``' keys."""
    lines = [knobs.BEGIN, ""]
    for cls in own_learners():
        lines += [f"### `algorithm={cls.name}`", "", *knobs.knob_table(cls.Config), ""]
    return "\n".join([*lines, knobs.END])


def write_docs(path: Path = DOCS) -> bool:
    """Rewrite the generated part of ``path``; returns whether it changed."""
    text = path.read_text()
    pattern = re.compile(re.escape(knobs.BEGIN) + ".*?" + re.escape(knobs.END), re.DOTALL)
    if not pattern.search(text):
        raise ValueError(f"{path} has no generated part ({knobs.BEGIN} ... {knobs.END})")
    new = pattern.sub(lambda _: generated(), text)
    path.write_text(new)
    return new != text


if __name__ == "__main__":
    print(f"{DOCS}: {'rewritten' if write_docs() else 'current'}", file=sys.stderr)
