"""Validation of a run's config: every value against its schema and range, every combination the
code cannot honour refused, naming the key, before any env or policy is built.

``validate`` checks what every run shares (the env, the kernel, the policy, the collector, the
logger, the evaluation, the memory a batch needs) and hands ``cfg.algorithm`` to its learner: the
learner's ``Config`` is its schema, its ``ranges`` its numeric keys' ranges, its ``check`` its own
rules (``kernel_rl.run.learners``); a group the learner does not read (``Learner.uses``) must be
``none``.
"""

from __future__ import annotations

import importlib.util
import math
from typing import cast

from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf

from kernel_rl.envs import (
    EnvShape,
    check_env,
    env_exists,
    evaluation_options,
    unknown_env,
    with_horizon,
)
from kernel_rl.objectives.critic import CRITICS, KernelRidgeCritic
from kernel_rl.objectives.exploration import EXPLORATIONS
from kernel_rl.registry import NONE
from kernel_rl.resources import check_device, check_memory
from kernel_rl.rkhs.compression import COMPRESSORS
from kernel_rl.rkhs.kernel_sum.backends import BACKENDS, backend_names
from kernel_rl.rkhs.kernels import Kernel, StationaryKernel, has_random_features
from kernel_rl.rkhs.lengthscale import AUTO, FILL, LENGTHSCALE_RANGE
from kernel_rl.run import knobs
from kernel_rl.run.checks import choices, finite_leaves, in_range, unknown_keys
from kernel_rl.run.collectors import COLLECTORS
from kernel_rl.run.evaluation import OBJECTIVES
from kernel_rl.run.knobs import Range
from kernel_rl.run.learners import LEARNERS, Learner
from kernel_rl.run.loggers import LOGGERS
from kernel_rl.run.schemas import EvaluateConfig, TrainConfig, algorithm_schema, schema

__all__ = ["RANGES", "check_kernel", "ranges_of", "validate"]


INF = math.inf

#: the allowed range of every numeric key outside ``algorithm``, as declared on the schemas'
#: fields (``knob``; keys whose value may be null are checked only when set). Every number is
#: also checked to be finite. Sizes are capped far above any run this machine class can hold, so
#: that a typo (1e12 envs) fails here and not in an allocation. The ``algorithm`` keys' ranges
#: are declared on their learner's ``Config`` fields.
RANGES: dict[str, Range] = {
    key: r for key, r in knobs.nested_ranges(TrainConfig()).items()
    if not key.startswith("algorithm.")
}  # fmt: skip


#: the keys that list an MLP's hidden widths (where a run has them), and the widest layer
WIDTHS = ("policy.parametric_hidden", "critic.hidden", "algorithm.hidden")
MAX_WIDTH = 2**16


def ranges_of(learner: type[Learner] | str) -> dict[str, Range]:
    """Every numeric key's range in a run of ``learner`` (a class or its registered name):
    the learner's own ``ranges`` under ``algorithm.`` first (an env key may interpolate one of
    them: a bad value is named where it was set), then ``RANGES``."""
    cls = LEARNERS.get(learner) if isinstance(learner, str) else learner
    return {**{f"algorithm.{key}": r for key, r in knobs.ranges(cls.Config).items()}, **RANGES}


def check_kernel(k: DictConfig) -> Kernel:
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

    Returns the config merged onto the ``TrainConfig`` schema and ``cfg.algorithm`` onto its
    learner's ``Config`` (so types are checked too). Checks run before any env or policy is
    built: numbers are finite and in ``RANGES`` (and the learner's ``ranges``), choices are
    known, the env names exist, and combinations the code cannot honour are refused.
    """
    if "shared_basis" in (cfg.get("critic") or {}):
        raise ValueError(
            "critic.shared_basis is now critic.basis: shared_basis=true is critic.basis=shared, "
            "false is critic.basis=fresh (and critic.basis=policy shares the policy's design)"
        )
    learner = _learner(cfg)
    cfg, evaluating = _merged(cfg, learner)
    learner.fill_defaults(cfg)
    _check_numbers(cfg, learner)
    check_device(str(cfg.device))
    shape = _check_env(cfg)
    _check_kernel_and_policy(cfg, shape)
    _check_groups(cfg)
    learner.check(cfg, shape)
    if not evaluating:
        learner.check_budget(cfg)
    _memory(cfg, shape.observation_dim, learner)
    return cfg


def _merged(cfg: DictConfig, learner: type[Learner]) -> tuple[DictConfig, bool]:
    """``cfg`` merged onto its schema (``EvaluateConfig`` when it names a checkpoint) with
    ``algorithm`` onto the learner's ``Config``, and whether it is an evaluation's."""
    try:
        evaluating = "checkpoint" in cfg.keys()  # (``in cfg`` is False while it is ???)
        if evaluating and OmegaConf.is_missing(cfg, "checkpoint"):
            raise ValueError(
                "checkpoint= is missing: python -m kernel_rl.evaluate checkpoint=<a policy file, "
                "a checkpoint or a run directory>"
            )
        structured = schema(EvaluateConfig if evaluating else TrainConfig)
        unknown_keys(cfg, structured)
        structured.algorithm = algorithm_schema(learner)
        unknown_keys(cfg.algorithm, structured.algorithm, "algorithm.")
        cfg = cast(DictConfig, OmegaConf.merge(structured, cfg))
    except ValueError:
        raise
    except Exception as err:  # omegaconf's ValidationError names the full key
        raise ValueError(f"invalid config: {err}") from err
    return cfg, evaluating


def _check_numbers(cfg: DictConfig, learner: type[Learner]) -> None:
    """Every number finite, every numeric key in its range, every width list of widths."""
    for resolve in (False, True):  # the key typed first, then what interpolations carry
        finite_leaves(OmegaConf.to_container(cfg, resolve=resolve, throw_on_missing=False))
    for key, bounds in ranges_of(learner).items():
        value = OmegaConf.select(cfg, key)
        if value is not None:
            in_range(key, value, *bounds)
    for key in WIDTHS:
        widths = OmegaConf.select(cfg, key)
        if widths is not None and not all(
            isinstance(w, int) and not isinstance(w, bool) and 1 <= w <= MAX_WIDTH for w in widths
        ):
            raise ValueError(
                f"{key} lists layer widths, each an integer in [1, {MAX_WIDTH}], got {list(widths)}"
            )


def _check_env(cfg: DictConfig) -> EnvShape:
    """The env names exist and their options build; returns the training env's shape."""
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
    return check_env(
        env["name"],
        with_horizon(env["name"], env["options"], env["max_steps"]),
        eval_name,
        with_horizon(eval_name, evaluation, env["max_steps"]),
    )


def _check_kernel_and_policy(cfg: DictConfig, shape: EnvShape) -> None:
    """The kernel builds, and the policy's head, normaliser, sums and noise fit it and the env."""
    k, p = cfg.kernel, cfg.policy
    kernel = check_kernel(k)
    if k.get("lengthscale") == AUTO and not isinstance(kernel, StationaryKernel):
        raise ValueError(
            f"kernel.lengthscale=auto sets a stationary kernel's lengthscales, not {kernel!r}'s"
        )
    if k.get("lengthscale") in (FILL, AUTO) and "basis_size" not in cfg.algorithm:
        raise ValueError(
            f"kernel.lengthscale={k.lengthscale} is sized to algorithm.basis_size, which "
            f"algorithm={cfg.algorithm.name} does not have: give kernel.lengthscale a number"
        )
    choices("policy.head", p.head, ("auto", "sigmoid", "softmax", "gaussian"))
    choices("policy.normalize", p.normalize, ("auto", "bounds", "none"))
    choices("policy.backend", p.backend, backend_names())
    choices("policy.noise", p.noise, ("white", "function"))
    if p.state_log_std and (shape.discrete or p.head not in ("auto", "gaussian")):
        raise ValueError(
            f"policy.state_log_std=true needs the Gaussian head on Box actions; env.name="
            f"{cfg.env.name} with policy.head={p.head} has logits, no log-std"
        )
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
        if not COLLECTORS.get(cfg.collector.name).in_process:
            raise ValueError(
                f"policy.noise=function redraws its functions in the learner's process: use "
                f"collector=sync, not collector={cfg.collector.name}"
            )
    if p.backend != "auto" and not BACKENDS.get(p.backend).supports(kernel):
        raise ValueError(f"policy.backend={p.backend} cannot sum {kernel!r} (no compiled profile)")
    if sum(t > 0 for t in (p.atol, p.tol, p.rtol)) > 1:
        raise ValueError(
            f"policy.atol={p.atol}, policy.tol={p.tol} and policy.rtol={p.rtol}: give one "
            "tolerance (set the others to 0)"
        )


def _check_groups(cfg: DictConfig) -> None:
    """The critic, compression, exploration, collector, logger and eval choices are known and
    their packages installed."""
    c, p, x = cfg.compression, cfg.policy, cfg.critic
    choices("critic.name", x.name, CRITICS.names())
    choices("critic.advantage", x.advantage, ("mc", "gae"))
    choices("critic.solver", x.solver, KernelRidgeCritic.SOLVERS)
    choices("compression.name", c.name, COMPRESSORS.names())
    choices("exploration.name", cfg.exploration.name, EXPLORATIONS.names())
    if COMPRESSORS.chosen(c.name) and c.budget > p.capacity:
        raise ValueError(f"compression.budget={c.budget} exceeds policy.capacity={p.capacity}")
    choices("collector.name", cfg.collector.name, COLLECTORS.names())
    choices("logger.name", cfg.logger.name, LOGGERS.names())
    collector, logger = COLLECTORS.get(cfg.collector.name), LOGGERS.get(cfg.logger.name)
    if cfg.collector.ray_address is not None and cfg.collector.ray_num_cpus is not None:
        raise ValueError(
            "collector.ray_num_cpus sizes a local Ray instance; with collector.ray_address the "
            "cluster has its own CPUs: leave ray_num_cpus null"
        )
    for key, option in (("collector.name", collector), ("logger.name", logger)):
        if option.requires is not None and importlib.util.find_spec(option.requires[0]) is None:
            module, extra = option.requires
            raise ValueError(
                f'{key}={option.name} needs the {module} package: pip install -e ".[{extra}]"'
            )
    choices("eval.objective", cfg.eval.objective, OBJECTIVES)


#: the config groups a learner may leave unread: their ``none`` option is required then
OPTIONAL_GROUPS = ("critic", "exploration", "compression")


def _learner(cfg: DictConfig) -> type[Learner]:
    """The learner ``algorithm.name`` names, with the groups it does not read set to ``none``
    (checked first: a group option's keys may reach into ``algorithm``)."""
    if not isinstance(cfg.get("algorithm"), DictConfig) or "name" not in cfg.algorithm:
        raise ValueError("algorithm.name is missing: choose a learner with algorithm=<name>")
    name = cfg.algorithm.name
    try:
        learner = LEARNERS.get(str(name))  # a dotted name imports its module first
    except ValueError as err:
        raise ValueError(f"algorithm.name={name!r}: {err}") from None
    for group in OPTIONAL_GROUPS:
        chosen = OmegaConf.select(cfg, f"{group}.name")
        if group not in learner.uses and chosen is not None and chosen != NONE:
            reads = ", ".join(learner.uses) or "no group beside algorithm"
            raise ValueError(
                f"{group}={chosen} with algorithm={name}: algorithm={name} does not read the "
                f"{group} group (it reads {reads}); set {group}=none"
            )
    return learner


#: bytes a collected step costs the learner, in float64 terms, per observation dimension and on
#: top (observation, next observation and the gradient's centres; rewards, flags, log-probs and
#: coefficients), and how many such copies the update holds at once besides the stored batches
BYTES_PER_DIM, BYTES_PER_STEP, WORKING_COPIES = 3 * 8, 16 * 8, 4


def _memory(cfg: DictConfig, d: int, learner: type[Learner]) -> None:
    """Refuse a batch (times the batches the learner stores) whose estimated memory exceeds half
    of this machine's."""
    frames, kept = learner.frames_per_batch(cfg), learner.stored_batches(cfg)
    need = frames * (BYTES_PER_DIM * d + BYTES_PER_STEP) * (kept + 1 + WORKING_COPIES)
    check_memory(
        need,
        f"env.batch_size x steps x workers = {frames} frames per batch (d={d}, with {kept} "
        "stored batches; lower env.batch_size or env.max_steps)",
    )
