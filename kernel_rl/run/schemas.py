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

import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from omegaconf import MISSING, DictConfig, OmegaConf

from kernel_rl.registry import NONE
from kernel_rl.rkhs.function import MAX_CAPACITY
from kernel_rl.rkhs.lengthscale import LENGTHSCALE_RANGE
from kernel_rl.run import knobs
from kernel_rl.run.knobs import knob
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
    "option",
    "generated",
    "own_learners",
    "schema",
    "write_docs",
]


INF = math.inf
LS = (*LENGTHSCALE_RANGE, True, True)  # a lengthscale's range, in normalised units


@dataclass
class EnvConfig:
    """The env and its copies. An env group option (``configs/env/*.yaml``) replaces the env as
    a whole: the schema Hydra composes on has no env defaults (``EnvConfig()``), while
    ``TrainConfig()`` holds the default run's env (``mountain_car_env``)."""

    name: str = knob(MISSING, "mountain_car, portfolio or a gymnasium id")
    eval_name: str | None = knob(None, "another env to evaluate on (null: name)")
    batch_size: int = knob(32, "env copies stepped together", (0, 2**20, False, True))
    max_steps: int = knob(400, "steps per env copy per collected batch; a project env's episode "
                          "limit (unless options.max_steps)", (0, 1e7, False, True))  # fmt: skip
    options: dict[str, Any] = knob({}, "the env's keyword arguments for training")
    eval_options: dict[str, Any] = knob({}, "option overrides for evaluation")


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
    """The kernel policy: f's head, capacity and kernel sums, the observation normaliser, an
    optional parametric part beside f, and the exploration noise (``KernelPolicy``,
    ``RKHSFunction``, ``kernel_rl.noise.FunctionNoise``)."""

    head: str = knob("auto", "auto | sigmoid | softmax | gaussian")
    capacity: int = knob(2000, "most kernels f holds", (0, MAX_CAPACITY, False, True))
    normalize: str | None = knob(None, "bounds (the box onto [-1, 1]^d) | auto (unbounded "
                                 "dimensions from data) | none; null: the learner's")  # fmt: skip
    init_log_std: float = knob(0.0, "the Gaussian head's initial log-std", (-20, 5, True, True))
    state_log_std: bool = knob(False, "the log-std a second RKHS output per action dimension")
    mean_bound: float | None = knob(3.0, "the pre-tanh mean c tanh(f / c) (null: f)",
                                    (0, 100, False, True))  # fmt: skip
    parametric_hidden: list[int] | None = knob(None, "a parametric part beside f: null none, [] "
                                               "a linear map, else an MLP's widths")  # fmt: skip
    parametric_lr: float = knob(1e-3, "the parametric part's Adam rate", (0, INF, False, False))
    backend: str = knob("dense", "kernel sums: dense | tree | grid | auto")
    atol: float = knob(1e-4, "a sum's error per unit of sum |a_i|", (0, 1, True, False))
    tol: float = knob(0.0, "a sum's error in f's units (0: unused)", (0, INF, True, False))
    rtol: float = knob(0.0, "a relative RMS error met on the data (0: unused)", (0, 1, True, False))
    noise: str = knob("white", "white (afresh each step) | function (state-dependent)")
    noise_features: int = knob(256, "the noise function's random Fourier features",
                               (0, 1e6, False, True))  # fmt: skip
    noise_lengthscale: float | None = knob(None, "its lengthscale (null: the kernel's)", LS)
    noise_correlation: float = knob(1.0, "its share of each step's noise variance",
                                    (0, 1, False, True))  # fmt: skip


@dataclass
class CriticConfig:
    """A baseline critic: an MLP or a kernel ridge regression fitted by TD(lambda) rounds on
    the batch and stored ones (``kernel_rl.objectives.critic``)."""

    name: str = knob("kernel", "none | mlp | kernel")
    advantage: str = knob("gae", "mc | gae")
    gae_lambda: float = knob(0.95, "GAE's lambda", (0, 1, True, True))
    hidden: list[int] = knob([64, 64], "the MLP's hidden widths")
    lr: float = knob(1e-3, "the MLP's Adam rate", (0, INF, False, False))
    updates: int = knob(5, "the MLP's most Adam steps per round", (0, 1e6, False, True))
    ridge: float = knob(1e-4, "the kernel critic's ridge", (0, INF, False, False))
    budget: int = knob(625, "the kernel critic's basis size", (0, 1e6, False, True))
    lengthscale: float | None = knob(None, "the kernel critic's (null: the kernel's)", LS)
    sweeps: int = knob(3, "fitted TD(lambda) rounds per iteration", (0, 100, False, True))
    stored_batches: int = knob(0, "past batches fitted beside the current one",
                               (0, 1000, True, True))  # fmt: skip
    basis: str = knob("fresh", "fresh (a draw per round) | shared (one draw, one factored Gram) "
                      "| policy (the policy's basis and design)")  # fmt: skip
    max_samples: int | None = knob(None, "most samples fitted (null: all)", (0, 1e9, False, True))
    solver: str = knob("sketch", "the kernel critic's least-squares solver")
    sketch_rows: int = knob(20_000, "the sketch's rows", (0, 1e9, False, True))
    tol: float = knob(1e-2, "the solver's relative tolerance", (0, 1, False, False))


@dataclass
class CompressionConfig:
    """The sparse compression of f after each step (``kernel_rl.rkhs.compression``)."""

    name: str = knob("random", "none | random | greedy")
    budget: int = knob(1500, "most kernels kept", (0, 1e8, False, True))
    tol: float = knob(0.0, "greedy: stop below this residual", (0, 1, True, False))
    eps: float = knob(1e-8, "the projection's ridge", (0, INF, True, False))


@dataclass
class ExplorationConfig:
    """An exploration bonus on the training rewards: ``density``, the intrinsic reward scale /
    sqrt(1 + n(y)) of a state's pseudo-count n(y) from the kernel density of the kept visited
    states (``kernel_rl.objectives.exploration.DensityBonus``)."""

    name: str = knob(NONE, "none | density")
    scale: float = knob(0.1, "the bonus's scale", (0, INF, False, False))
    memory: int = knob(2048, "visited states kept", (0, 1e7, False, True))
    lengthscale: float | None = knob(None, "its kernel's (null: the policy's)", LS)


@dataclass
class CollectorConfig:
    """How batches are collected: sync (torchrl ``Collector``) | multi_sync
    (``MultiSyncCollector``, a process per worker) | ray (``RayCollector``: remote collectors of
    ``env.batch_size`` copies each)."""

    name: str = knob("sync", "sync | multi_sync | ray")
    num_workers: int = knob(2, "worker processes or remote collectors", (0, 256, False, True))
    ray_address: str | None = knob(None, "the Ray instance (null: a local one)")
    ray_num_cpus: int | None = knob(None, "a local Ray's CPUs", (0, 4096, False, True))
    cpus_per_worker: int = knob(1, "CPUs (and torch threads) per remote collector",
                                (0, 4096, False, True))  # fmt: skip


@dataclass
class LoggerConfig:
    """Where metrics go: csv | tensorboard | mlflow (torchrl's ``MLFlowLogger``: metrics, the
    resolved config as params, checkpoint, summary and PNGs as artifacts)."""

    name: str = knob("csv", "csv | tensorboard | mlflow")
    progress: bool = knob(True, "a progress bar")
    tracking_uri: str | None = knob(None, "mlflow's store (null: sqlite:///<run dir>/mlflow.db)")
    experiment: str = knob("kernel_rl", "mlflow's experiment")


@dataclass
class EvalConfig:
    """The evaluation every ``every`` iterations and at the end."""

    episodes: int = knob(10, "episodes per evaluation", (0, 1e6, False, True))
    every: int = knob(5, "iterations between evaluations", (0, 1e9, False, True))
    greedy: bool = knob(True, "evaluate the greedy (mode) actions")
    stochastic: bool = knob(False, "also evaluate sampled actions")
    seed: int = knob(12345, "the evaluation episodes' first reset seed", (0, 2**31 - 1, True, True))
    stop_near_optimal: bool = knob(False, "end the run at the first near-optimal evaluation")
    objective: str = knob("return", "the metric run() returns (a sweeper's objective)")
    gamma: float | None = knob(None, "the discounted return's discount (null: algorithm.gamma)",
                               (0, 1, True, True))  # fmt: skip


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
    """A training run: its own keys, then one node per config group."""

    seed: int = knob(0, "seeds torch, the envs and every generator", (0, 2**31 - 1, True, True))
    device: str = knob("cpu", "cpu | cuda[:n]")
    run_dir: str | None = knob(None, "the run directory (null: Hydra's)")
    resume: str | None = knob(None, "a run directory or checkpoint to continue")
    resume_allow_changes: bool = knob(False, "resume with a changed config")
    threads: int | None = knob(None, "torch threads (null: the cores, or a share per parallel job)",
                               (0, 4096, False, True))  # fmt: skip
    checkpoint_every: int = knob(10, "iterations between checkpoints", (0, 1e9, False, True))
    plots: bool = knob(True, "the PNGs at the end")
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


#: the Hydra config tree (``configs/``)
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
#: the groups whose options are presets of their dataclass (an env option replaces the env)
PRESET_GROUPS = ("policy", "critic", "compression", "exploration", "collector", "logger")


def option_layers(group: str, name: str) -> list[dict[str, Any]]:
    """The YAML of ``group``'s option ``name`` and of the options its ``defaults`` list
    extends, base first (a ValueError naming the options for an unknown one)."""
    path = CONFIG_DIR / group / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        raise ValueError(f"{group} has no option {name!r}; options: {', '.join(known)}")
    node = cast(dict, OmegaConf.to_container(OmegaConf.load(path)) or {})
    bases = [d for d in node.get("defaults", []) if isinstance(d, str) and d != "_self_"]
    return [layer for b in bases for layer in option_layers(group, b)] + [node]


def option(group: str, name: str) -> Any:
    """``group``'s dataclass as the option ``name`` composes it on the command line (its YAML's
    keys, and those of the options it extends, over the dataclass's defaults), so that a run
    built from Python gets what ``group=name`` gets: ``option("critic", "mlp")`` is
    ``CriticConfig(name="mlp", advantage="mc", sweeps=1)``. ``group`` is one of
    ``PRESET_GROUPS``."""
    if group not in PRESET_GROUPS:
        raise ValueError(f"group {group!r}: options are presets of {', '.join(PRESET_GROUPS)}")
    keys: dict[str, Any] = {}
    for layer in option_layers(group, name):
        keys.update({k: v for k, v in layer.items() if k != "defaults"})
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(GROUPS[group]()), keys))


# ------------------------------------------------------- the generated key tables
DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def own_learners() -> list[type[Learner]]:
    """The learners registered from inside ``kernel_rl`` (not an extension's)."""
    classes = [LEARNERS.get(name) for name in LEARNERS.names()]
    return [cls for cls in classes if cls.__module__.startswith("kernel_rl.")]


#: the config groups whose node is a dataclass of this module, by their key
GROUPS: dict[str, type] = {
    "env": EnvConfig, "policy": PolicyConfig, "critic": CriticConfig,
    "compression": CompressionConfig, "exploration": ExplorationConfig,
    "collector": CollectorConfig, "logger": LoggerConfig, "eval": EvalConfig,
}  # fmt: skip
#: ``TrainConfig``'s nodes, each a group's (the kernel's and the learner's documented apart)
NODES = (*GROUPS, "kernel", "algorithm", "search")


def generated() -> str:
    """The generated part of docs/configuration.md: the run's own keys, each group's and each
    of ``own_learners``' keys."""
    lines = [knobs.BEGIN, "", "### the run's own keys", "",
             *knobs.knob_table(TrainConfig, skip=NODES), ""]  # fmt: skip
    for group, cls in GROUPS.items():
        lines += [f"### `{group}`", "", *knobs.knob_table(cls), ""]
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
