"""Construction helpers: one function per component, from the (validated) run config."""

from __future__ import annotations

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor

import envs
from kernel_rl.compression import Compressor, GreedyBasis, RandomSubset
from kernel_rl.kernels import Kernel, LaplacianKernel, MaternKernel, RBFKernel
from kernel_rl.objectives import FunctionalReinforceLoss, KernelRidgeCritic, make_mlp_critic
from kernel_rl.policy import ActionSpace, ObservationNormalizer, make_kernel_actor, resolve_head
from kernel_rl.update import FunctionalUpdate, StepSize


def make_env(
    cfg: DictConfig,
    *,
    evaluation: bool = False,
    batch_size: int | None = None,
    seed: int | None = None,
) -> EnvBase:
    """The training env, or the evaluation env (``env.eval_name`` with ``env.eval_options``)."""
    options = OmegaConf.to_container(cfg.env.options, resolve=True)
    name = cfg.env.name
    if evaluation:
        if cfg.env.eval_name is not None and cfg.env.eval_name != name:
            name, options = cfg.env.eval_name, {}
        options.update(OmegaConf.to_container(cfg.env.eval_options, resolve=True))
    if name == "mountain_car":
        options.setdefault("max_steps", cfg.env.max_steps)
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
        spec.space.low.reshape(flat)[0].cpu(), spec.space.high.reshape(flat)[0].cpu()
    )


def make_kernel(cfg: DictConfig) -> Kernel:
    ls = cfg.kernel.lengthscale
    ls = list(ls) if isinstance(ls, ListConfig) else float(ls)
    if cfg.kernel.name == "rbf":
        return RBFKernel(ls)
    if cfg.kernel.name == "laplacian":
        return LaplacianKernel(ls)
    return MaternKernel(ls, nu=cfg.kernel.nu)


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
        make_kernel(cfg),
        capacity=cfg.policy.capacity,
        head=cfg.policy.head,
        normalizer=make_normalizer(cfg, env),
        parametric=parametric,
        init_log_std=cfg.policy.init_log_std,
        backend=cfg.policy.backend,
        atol=cfg.policy.atol,
        device=cfg.device,
    )


def make_critic(cfg: DictConfig, env: EnvBase) -> nn.Module | None:
    d = observation_dim(env)
    if cfg.critic.name == "mlp":
        return make_mlp_critic(d, tuple(cfg.critic.hidden), make_normalizer(cfg, env)).to(
            cfg.device
        )
    if cfg.critic.name == "kernel":
        kernel = RBFKernel(cfg.critic.lengthscale)
        return KernelRidgeCritic(
            kernel, d, cfg.critic.ridge, cfg.critic.budget, make_normalizer(cfg, env)
        ).to(cfg.device)
    return None


def make_loss(
    cfg: DictConfig, actor: ProbabilisticActor, critic: nn.Module | None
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
        importance=a.importance if a.reuse_batches > 0 else "none",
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


def make_update(cfg: DictConfig, generator: torch.Generator) -> FunctionalUpdate:
    a, c = cfg.algorithm, cfg.compression
    step = StepSize(
        a.step, eta=a.eta, decay_steps=a.decay_steps, decay_power=a.decay_power, delta=a.delta
    )
    gradient = (
        None if c.gradient_budget is None else make_compressor(cfg, c.gradient_budget, generator)
    )
    return FunctionalUpdate(
        step, a.regularization, make_compressor(cfg, c.budget, generator), gradient
    )
