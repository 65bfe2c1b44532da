"""Construction helpers: one function per component, from the (validated) run config. The run's
parts are made once by ``kernel_rl.run.parts.build``; a learner makes its own with these."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, cast

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.record.loggers.mlflow import MLFlowLogger  # mlflow itself is imported on use
from torchrl.weight_update import SharedMemWeightSyncScheme

from kernel_rl import envs
from kernel_rl.noise import FunctionNoise
from kernel_rl.objectives import Critic, FunctionalReinforceLoss, KernelRidgeCritic, MLPCritic
from kernel_rl.objectives.exploration import DensityBonus
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim import FunctionalOptimizer, make_basis
from kernel_rl.policy import (
    ActionSpace,
    ObservationNormalizer,
    make_kernel_actor,
    policy_of,
    resolve_head,
)
from kernel_rl.rkhs.compression import Compressor, GreedyBasis, RandomSubset
from kernel_rl.rkhs.kernels import Kernel
from kernel_rl.rkhs.lengthscale import AUTO, FILL, fill_lengthscale
from kernel_rl.run.evaluation import Evaluator


def make_env(
    cfg: DictConfig,
    *,
    evaluation: bool = False,
    batch_size: int | None = None,
    seed: int | None = None,
) -> EnvBase:
    """The training env, or the evaluation env: ``env.eval_name`` (default: the training env
    without its training-only options, e.g. reward shaping) with ``env.eval_options``."""
    options = cast(dict[str, Any], OmegaConf.to_container(cfg.env.options, resolve=True))
    name = cfg.env.name
    if evaluation:
        if cfg.env.eval_name is not None and cfg.env.eval_name != name:
            name, options = cfg.env.eval_name, {}
        options = envs.evaluation_options(name, options)
        options.update(cast(dict, OmegaConf.to_container(cfg.env.eval_options, resolve=True)))
    options = envs.with_horizon(name, options, cfg.env.max_steps)
    return envs.make_env(
        name,
        batch_size=batch_size or cfg.env.batch_size,
        device=cfg.device,
        seed=cfg.seed if seed is None else seed,
        **options,
    )


def observation_dim(env: EnvBase) -> int:
    return int(env.observation_spec["observation"].shape[-1])


def make_normalizer(cfg: DictConfig, env: EnvBase) -> ObservationNormalizer:
    spec = env.observation_spec["observation"]
    d = observation_dim(env)
    if cfg.policy.normalize == "none" or not hasattr(spec.space, "low"):
        return ObservationNormalizer.identity(d)
    flat = (-1, d)
    return ObservationNormalizer.from_bounds(
        spec.space.low.reshape(flat)[0].cpu(),
        spec.space.high.reshape(flat)[0].cpu(),
        fit_unbounded=cfg.policy.normalize == "auto",
    )


def make_kernel(cfg: DictConfig, lengthscale=None, observation_dim: int | None = None) -> Kernel:
    """The kernel group's kernel, by ``_target_`` (with another lengthscale if given; ``fill``
    resolved for ``observation_dim``; ``auto``: d ``fill`` values, which the first batch sets,
    ``kernel_rl.run.loop.fit_lengthscales``); a per-dimension lengthscale must have d values."""
    if lengthscale is None and cfg.kernel.get("lengthscale") in (FILL, AUTO):
        lengthscale = cfg.kernel.lengthscale
    if lengthscale in (FILL, AUTO):
        if observation_dim is None:
            raise ValueError(f"kernel.lengthscale={lengthscale} needs the observation dimension")
        fill = fill_lengthscale(cfg.algorithm.basis_size, observation_dim)
        lengthscale = fill if lengthscale == FILL else [fill] * observation_dim
    overrides = {} if lengthscale is None else {"lengthscale": lengthscale}
    kernel = instantiate(cfg.kernel, **overrides, _convert_="all")
    if None not in (observation_dim, kernel.input_dim) and kernel.input_dim != observation_dim:
        key = "kernel.lengthscale" if lengthscale is None else "critic.lengthscale"
        raise ValueError(
            f"{key} has {kernel.input_dim} values but the env's observations have "
            f"d={observation_dim}: give one value, or {observation_dim}"
        )
    return kernel


def make_actor(cfg: DictConfig, env: EnvBase) -> ProbabilisticActor:
    d = observation_dim(env)
    single = env.action_spec[(0,) * env.batch_dims] if env.batch_dims else env.action_spec
    parametric = None
    if cfg.policy.parametric_hidden:
        _, out = resolve_head(ActionSpace.from_spec(single), cfg.policy.head)
        parametric = MLP(
            in_features=d,
            out_features=out,
            num_cells=list(cfg.policy.parametric_hidden),
            activation_class=nn.Tanh,
        )
        nn.init.zeros_(parametric[-1].weight)  # start from the pure kernel policy
        nn.init.zeros_(parametric[-1].bias)
    return make_kernel_actor(
        single,
        d,
        make_kernel(cfg, observation_dim=d),
        capacity=cfg.policy.capacity,
        head=cfg.policy.head,
        normalizer=make_normalizer(cfg, env),
        parametric=parametric,
        init_log_std=cfg.policy.init_log_std,
        mean_bound=cfg.policy.mean_bound,
        backend=cfg.policy.backend,
        atol=cfg.policy.atol,
        tol=cfg.policy.tol,
        rtol=cfg.policy.rtol,
        device=cfg.device,
    )


def make_critic(cfg: DictConfig, env: EnvBase) -> Critic | None:
    d = observation_dim(env)
    if cfg.critic.name == "mlp":
        return MLPCritic(
            d, tuple(cfg.critic.hidden), make_normalizer(cfg, env), cfg.critic.lr,
            cfg.critic.updates,
        ).to(cfg.device)  # fmt: skip
    if cfg.critic.name == "kernel":
        kernel = make_kernel(cfg, cfg.critic.lengthscale, observation_dim=d)
        budget = cfg.critic.budget
        if cfg.critic.basis == "policy":  # the policy's basis: its size
            budget = make_basis(cfg.algorithm.basis, cfg.algorithm.basis_size).count(d)
        return KernelRidgeCritic(
            kernel,
            d,
            cfg.critic.ridge,
            budget,
            make_normalizer(cfg, env),
            max_samples=cfg.critic.max_samples,
        ).to(cfg.device)
    return None


def make_bonus(cfg: DictConfig, env: EnvBase) -> DensityBonus | None:
    """The exploration group's bonus (None for ``exploration=none``)."""
    x = cfg.exploration
    if x.name == "none":
        return None
    kernel = make_kernel(cfg, x.lengthscale, observation_dim=observation_dim(env))
    generator = torch.Generator().manual_seed(cfg.seed + 2)
    return DensityBonus(kernel.to(cfg.device), x.scale, x.memory, generator, cfg.device)


def make_noise(cfg: DictConfig, actor: ProbabilisticActor) -> FunctionNoise | None:
    """The collector's state-dependent noise (None for ``policy.noise=white``)."""
    if cfg.policy.noise == "white":
        return None
    p = cfg.policy
    return FunctionNoise(actor, cfg.env.batch_size, p.noise_features, seed=cfg.seed,
                         lengthscale=p.noise_lengthscale, correlation=p.noise_correlation)  # fmt: skip


def make_loss(
    cfg: DictConfig, actor: ProbabilisticActor, critic: Critic | None
) -> FunctionalReinforceLoss:
    a = cfg.algorithm
    return FunctionalReinforceLoss(
        actor,
        gamma=a.gamma,
        returns=a.returns,
        baseline=a.baseline,
        critic=critic,
        advantage=cfg.critic.advantage,
        gae_lambda=cfg.critic.gae_lambda,
        normalize_advantage=a.normalize_advantage,
        importance=a.importance if a.reuse_batches > 0 or a.epochs > 1 else "none",
        importance_clip=a.importance_clip,
        entropy_coef=a.entropy_coef,
    )


def make_compressor(cfg: DictConfig, budget: int, generator: torch.Generator) -> Compressor | None:
    c = cfg.compression
    if c.name == "random":
        return RandomSubset(budget, c.eps, generator)
    if c.name == "greedy":
        return GreedyBasis(budget, c.tol, c.eps)
    return None


def make_optimizer(
    cfg: DictConfig, actor: ProbabilisticActor, generator: torch.Generator
) -> FunctionalOptimizer:
    """The functional optimizer of the policy's f, with its own generator (``algorithm``'s
    direction, step rule, basis and regularization; ``reject_worse`` where the learner has it)."""
    a = cfg.algorithm
    function = policy_of(actor).function
    extra = {"reject_worse": a.reject_worse} if "reject_worse" in a else {}
    return FunctionalOptimizer(
        function,
        HeadGeometry(actor),
        instantiate(a.direction, _convert_="all"),
        instantiate(a.step, **extra, _convert_="all"),
        make_basis(a.basis, a.basis_size, generator),
        a.regularization,
        make_compressor(cfg, cfg.compression.budget, generator),
        generator,
    )


def make_evaluator(cfg: DictConfig) -> Evaluator:
    """The evaluation of ``eval.*`` on the evaluation env (``env.eval_name``/``eval_options``)."""
    return Evaluator(
        cfg, lambda n: make_env(cfg, evaluation=True, batch_size=n, seed=cfg.eval.seed)
    )


def make_logger(cfg: DictConfig, run_dir: Path) -> Logger:
    """The ``logger`` group's torchrl logger, with the resolved config logged as its params
    (flat dotted keys)."""
    logger: Logger
    if cfg.logger.name == "mlflow":
        uri, artifacts = cfg.logger.tracking_uri, None
        if uri is None:  # a store of the run's own, its artifacts beside it
            uri = f"sqlite:///{(run_dir / 'mlflow.db').resolve()}"
            artifacts = (run_dir / "mlartifacts").resolve().as_uri()
        logger = MLFlowLogger(cfg.logger.experiment, uri, artifact_location=artifacts)
    elif cfg.logger.name == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger("logs", log_dir=str(run_dir))
    else:
        logger = CSVLogger("logs", log_dir=str(run_dir))
    logger.log_hparams(flat_config(cfg))
    return logger


def flat_config(cfg: DictConfig) -> dict[str, str]:
    """The resolved config as ``{"algorithm.gamma": "0.98", ...}`` (lists as their repr)."""
    flat: dict[str, str] = {}

    def visit(node: Any, prefix: str) -> None:
        if isinstance(node, dict) and node:
            for k, v in node.items():
                visit(v, f"{prefix}{k}.")
        else:
            flat[prefix[:-1]] = str(node)

    visit(OmegaConf.to_container(cfg, resolve=True), "")
    return flat


def close_logger(logger: Logger, artifacts: list[Path]) -> None:
    """End the logger's run: with mlflow, ``artifacts`` (the files that exist) are logged and
    the run is marked finished."""
    if isinstance(logger, MLFlowLogger):
        import mlflow

        for path in artifacts:
            if path.is_file():
                mlflow.log_artifact(str(path))
        mlflow.end_run()


def make_collector(cfg: DictConfig, env: EnvBase, actor, frames: int, reset_each: bool):
    """A torchrl collector of ``frames`` steps per env copy set: ``[B, T]`` batches, or
    ``[workers, B, T]`` with ``collector=multi_sync | ray``."""
    common = dict(
        total_frames=-1, reset_at_each_iter=reset_each, auto_register_policy_transforms=False
    )
    if cfg.collector.name == "ray":
        return make_ray_collector(cfg, actor, frames, reset_each)
    if cfg.collector.name == "multi_sync":
        workers = cfg.collector.num_workers
        return MultiSyncCollector(
            [lambda: make_env(cfg)] * workers,
            actor,
            frames_per_batch=frames * workers,
            cat_results="stack",
            # workers read a private copy, refreshed by update_policy_weights_() after each update:
            # the policy's fixed-capacity buffers make that in-place copy possible
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
    return Collector(env, actor, frames_per_batch=frames, **common)


def make_ray_collector(cfg: DictConfig, actor, frames: int, reset_each: bool):
    """torchrl's ``RayCollector``: ``collector.num_workers`` remote ``Collector`` objects, each
    of ``frames`` steps of its own ``env.batch_size`` copies, stacked into ``[workers, B, T]``. The
    policy reaches them through Ray's weight sync (``update_policy_weights_``); the Ray instance
    is the cluster at ``collector.ray_address``, or a local one torchrl starts and stops."""
    from torchrl.collectors.distributed import RayCollector

    c, workers = cfg.collector, cfg.collector.num_workers
    init = {"address": c.ray_address, "include_dashboard": False, "log_to_driver": False}
    if c.ray_address is None:
        init["num_cpus"] = c.ray_num_cpus or os.cpu_count()
    cuda = torch.device(cfg.device).type == "cuda"
    collector = RayCollector(
        [lambda: make_env(cfg)] * workers,
        actor,
        frames_per_batch=frames * workers,
        total_frames=sys.maxsize,  # RayCollector has no "unbounded" (-1): the loop stops it
        collector_class=Collector,
        collector_kwargs={"auto_register_policy_transforms": False},
        num_collectors=workers,
        sync=True,
        reset_at_each_iter=reset_each,
        ray_init_config=init,
        remote_configs={
            "num_cpus": c.cpus_per_worker,
            "num_gpus": 1 / workers if cuda else 0,
            # each worker's torch uses the CPUs it reserved (Ray would set OMP_NUM_THREADS=1)
            "runtime_env": {"env_vars": {"OMP_NUM_THREADS": str(c.cpus_per_worker)}},
        },
    )
    collector.update_policy_weights_(actor)  # the workers' copies are the learner's from now on
    return collector
