"""Construction helpers: one function per component, from the (validated) run config. The run's
parts are made once by ``kernel_rl.run.components.build``; a learner makes its own with these."""

from __future__ import annotations

from typing import Any, cast

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl import envs
from kernel_rl.noise import FunctionNoise
from kernel_rl.objectives import Critic, FunctionalReinforceLoss
from kernel_rl.objectives.critic import CRITICS
from kernel_rl.objectives.exploration import EXPLORATIONS, ExplorationBonus
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim import FunctionalOptimizer, make_basis
from kernel_rl.policy import (
    ObservationNormalizer,
    make_kernel_actor,
    policy_of,
)
from kernel_rl.rkhs.compression import COMPRESSORS, Compressor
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
    hidden = cfg.policy.parametric_hidden  # None: none; []: a linear map
    return make_kernel_actor(
        single,
        d,
        make_kernel(cfg, observation_dim=d),
        capacity=cfg.policy.capacity,
        head=cfg.policy.head,
        normalizer=make_normalizer(cfg, env),
        parametric=None if hidden is None else list(hidden),
        init_log_std=cfg.policy.init_log_std,
        mean_bound=cfg.policy.mean_bound,
        state_log_std=cfg.policy.state_log_std,
        backend=cfg.policy.backend,
        atol=cfg.policy.atol,
        tol=cfg.policy.tol,
        rtol=cfg.policy.rtol,
        device=cfg.device,
    )


def make_critic(cfg: DictConfig, env: EnvBase) -> Critic | None:
    """The ``critic`` group's critic (None for ``critic=none``)."""
    x = cfg.critic
    if not CRITICS.chosen(x.name):
        return None
    d = observation_dim(env)
    budget = x.get("budget")
    if x.get("basis") == "policy":  # the policy's basis: its size
        budget = make_basis(cfg.algorithm.basis, cfg.algorithm.basis_size).count(d)
    return (
        CRITICS.get(x.name)
        .from_config(
            x,
            observation_dim=d,
            normalizer=make_normalizer(cfg, env),
            kernel=lambda lengthscale: make_kernel(cfg, lengthscale, observation_dim=d),
            budget=budget,
        )
        .to(cfg.device)
    )


def make_bonus(cfg: DictConfig, env: EnvBase) -> ExplorationBonus | None:
    """The ``exploration`` group's bonus (None for ``exploration=none``)."""
    e = cfg.exploration
    if not EXPLORATIONS.chosen(e.name):
        return None
    kernel = make_kernel(cfg, e.lengthscale, observation_dim=observation_dim(env))
    generator = torch.Generator().manual_seed(cfg.seed + 2)
    return EXPLORATIONS.get(e.name).from_config(e, kernel.to(cfg.device), generator, cfg.device)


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
    """The ``compression`` group's compressor of ``budget`` kernels (None for ``none``)."""
    c = cfg.compression
    if not COMPRESSORS.chosen(c.name):
        return None
    return COMPRESSORS.get(c.name).from_config(c, budget, generator)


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
