"""The training loop: collect -> loss -> functional update (+ compression) -> log, checkpoint.

``run(cfg)`` is what ``train.py`` calls under Hydra; it also runs from Python on a config built
from ``kernel_rl.config.TrainConfig``. Each iteration reseeds the env and torch from
(seed, iteration) and the collector resets the env, so a run stopped after iteration k and
resumed from its checkpoint ends with the same policy as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import ListStorage, ReplayBuffer
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

import envs
from kernel_rl import builders
from kernel_rl.checkpoint import FILENAME, TrainState, load_checkpoint, save_checkpoint
from kernel_rl.config import validate
from kernel_rl.evaluate import evaluate_policy, first_episode_mask, optimum_for
from kernel_rl.objectives import KernelRidgeCritic, OnlineGPOMDP
from kernel_rl.plots import plot_learning_curve, plot_policy_slice
from kernel_rl.policy import policy_of

__all__ = ["run"]

NEAR_OPTIMAL = 1.05


def output_dir(cfg: DictConfig) -> Path:
    """``run_dir`` if set, else Hydra's run dir (version_base 1.3 does not chdir), else a fresh
    ``outputs/python/<time>-<pid>`` outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    if cfg.run_dir is not None:
        path = Path(cfg.run_dir)
    elif HydraConfig.initialized():
        path = Path(HydraConfig.get().runtime.output_dir)
    else:
        path = Path("outputs") / "python" / f"{time.strftime('%Y-%m-%d_%H-%M-%S')}-{os.getpid()}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def iteration_seed(seed: int, iteration: int) -> int:
    return (seed * 1_000_003 + iteration) % (2**31)


@contextmanager
def graceful_stop():
    """SIGINT / SIGTERM set ``stop["requested"]``; the loop stops at the end of the iteration."""
    stop = {"requested": False}

    def handler(signum, frame):
        if stop["requested"]:  # a second signal: stop now
            raise KeyboardInterrupt
        stop["requested"] = True

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for s in previous:
            signal.signal(s, handler)
    except ValueError:  # not the main thread (e.g. a joblib worker thread): no handlers
        previous = {}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def make_logger(cfg: DictConfig, run_dir: Path) -> Logger:
    if cfg.logger.name == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger("logs", log_dir=str(run_dir))
    return CSVLogger("logs", log_dir=str(run_dir))


def make_collector(cfg: DictConfig, env, actor, frames: int, reset_each: bool):
    """A torchrl collector of ``frames`` steps per env copy set (``[B, T]`` batches)."""
    common = dict(
        total_frames=-1, reset_at_each_iter=reset_each, auto_register_policy_transforms=False
    )
    if cfg.collector.name == "multi_sync":
        workers = cfg.collector.num_workers
        return MultiSyncCollector(
            [lambda: builders.make_env(cfg)] * workers,
            actor,
            frames_per_batch=frames * workers,
            cat_results="stack",
            # workers read a private copy, refreshed by update_policy_weights_() after each update:
            # the policy's fixed-capacity buffers make that in-place copy possible
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
    return Collector(env, actor, frames_per_batch=frames, **common)


def chronological(replay: ReplayBuffer) -> list[TensorDictBase]:
    """The stored batches, oldest first (the ring buffer's order depends on where it wrapped)."""
    return sorted(replay.storage, key=lambda b: int(b["collector", "iteration"].reshape(-1)[0]))


def episode_stats(batch: TensorDictBase) -> dict[str, float]:
    mask = batch["collector", "mask"]
    reward = batch["next", "reward"].reshape(mask.shape)
    return {
        "train/return_mean": float(torch.where(mask, reward, 0).sum(-1).mean()),
        "train/episode_length": float(mask.sum(-1).double().mean()),
    }


def online_gradient(batch, gpomdp: OnlineGPOMDP) -> tuple:
    """Algorithm 1 over the steps of ``batch`` [B, T]: (gradient terms, mean reward)."""
    batch.set(("collector", "mask"), torch.ones(batch.shape, dtype=torch.bool, device=batch.device))
    for t in range(batch.shape[-1]):
        gpomdp.step(batch[:, t])
    return gpomdp.gradient(), float(batch["next", "reward"].mean())


def batch_gradient(batch, it: int, loss, replay: ReplayBuffer, optimizers: dict) -> tuple:
    """The functional gradient of the current batch and the stored ones (importance-weighted,
    averaged); steps the parametric part from the same surrogate.

    Returns (gradient terms, the current batch's loss output, metrics)."""
    batch.set(("collector", "mask"), first_episode_mask(batch["next", "done"]))
    batch.set(("collector", "iteration"), torch.full(batch.shape, it, device=batch.device))
    replay.extend([batch])
    outs = [loss(old) for old in chronological(replay)]
    out = outs[-1]
    gradient = torch.cat([o["gradient"] for o in outs])
    gradient["coefficients"] /= len(outs)
    if "policy" in optimizers:
        optimizers["policy"].zero_grad()
        (sum(o["loss_objective"] for o in outs) / len(outs)).backward()
        optimizers["policy"].step()
    metrics = {
        **episode_stats(batch),
        "train/entropy": float(out["entropy"]),
        "train/ess": float(out["ess"]),
    }
    if "loss_critic" in out.keys():
        metrics["train/loss_critic"] = float(out["loss_critic"].detach())
    return gradient, out, metrics


def fit_critic(critic, optimizer, out: TensorDictBase, cfg: DictConfig, generator) -> None:
    """Regress the critic on the loss's value targets: refit the kernel critic, or take
    ``critic.updates`` Adam steps of the MLP's squared error."""
    obs, target = out["critic", "observation"], out["critic", "value_target"]
    if isinstance(critic, KernelRidgeCritic):
        critic.fit(obs, target, generator)
        return
    key = critic.in_keys[0]
    for _ in range(cfg.critic.updates):
        optimizer.zero_grad()
        value = critic(TensorDict({key: obs}, batch_size=[obs.shape[0]]))[critic.out_keys[0]]
        ((value - target.to(value.dtype)) ** 2).mean().backward()
        optimizer.step()


def evaluate_iteration(actor, cfg: DictConfig, optimum: int | None, state: TrainState) -> dict:
    """``eval/*`` metrics (greedy unless ``eval.greedy=false``) and, with ``eval.stochastic``,
    ``eval_stochastic/*``; records the first iteration within 1.05x of the optimum."""
    metrics = {}
    modes = [("eval", cfg.eval.greedy)] + (
        [("eval_stochastic", False)] if cfg.eval.stochastic else []
    )
    for prefix, greedy in modes:
        ev = evaluate_policy(actor, cfg, greedy=greedy)
        metrics.update({f"{prefix}/{k}": v for k, v in ev.items()})
        steps = ev.get("steps_to_goal")
        near = (
            optimum is not None
            and steps is not None
            and ev.get("goal_rate") == 1.0
            and steps <= NEAR_OPTIMAL * optimum
        )
        if near and state.near_optimal.get(prefix) is None:
            state.near_optimal[prefix] = state.iteration
    return metrics


def run(cfg: DictConfig) -> float:
    """Train a kernel policy as the config says; returns the final evaluation return."""
    cfg = validate(cfg)
    run_dir = output_dir(cfg)
    start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    a = cfg.algorithm
    env = builders.make_env(cfg)
    actor = builders.make_actor(cfg, env)
    function = policy_of(actor).function
    critic = builders.make_critic(cfg, env)
    loss = builders.make_loss(cfg, actor, critic)
    generator = torch.Generator().manual_seed(cfg.seed)
    update = builders.make_update(cfg, generator)
    optimizers = {}
    if params := [p for p in actor.parameters() if p.requires_grad]:
        optimizers["policy"] = torch.optim.Adam(params, lr=cfg.policy.parametric_lr)
    if critic is not None and not isinstance(critic, KernelRidgeCritic):
        optimizers["critic"] = torch.optim.Adam(critic.parameters(), lr=cfg.critic.lr)
    replay = ReplayBuffer(storage=ListStorage(a.reuse_batches + 1))
    state = TrainState()
    if cfg.resume:
        ckpt = load_checkpoint(cfg.resume, device=cfg.device)
        actor.load_state_dict(ckpt["policy"]["state_dict"])
        if critic is not None and ckpt["critic"] is not None:
            critic.load_state_dict(ckpt["critic"])
        for name, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][name])
        if ckpt["generator"] is not None:
            generator.set_state(ckpt["generator"])
        for old in ckpt["replay"]:
            replay.extend([old.to(cfg.device)])
        state = ckpt["state"]
    OmegaConf.save(cfg, run_dir / "config.yaml")
    logger = make_logger(cfg, run_dir)
    optimum = optimum_for(cfg)
    online = a.name == "online"
    steps = a.update_every if online else cfg.env.max_steps
    collector = make_collector(cfg, env, actor, cfg.env.batch_size * steps, reset_each=not online)
    gpomdp = (
        OnlineGPOMDP(
            actor, cfg.env.batch_size, a.beta, cfg.env.batch_size * steps + function.capacity
        )
        if online
        else None
    )
    batch = out = None
    bar = tqdm(
        total=a.iterations, initial=state.iteration, disable=not cfg.logger.progress, desc="train"
    )
    ckpt_path = run_dir / FILENAME

    wall_before = state.wall_time_s

    def checkpoint() -> Path:
        state.wall_time_s = wall_before + time.perf_counter() - start
        return save_checkpoint(
            ckpt_path,
            cfg=cfg,
            state=state,
            actor=actor,
            critic=critic,
            optimizers=optimizers,
            generator=generator,
            replay=chronological(replay),
        )

    iterator = iter(collector)
    interrupted = False
    with graceful_stop() as stop:
        while state.iteration < a.iterations:
            it = state.iteration
            t0 = time.perf_counter()
            if not online or it == 0:
                s = iteration_seed(cfg.seed, it)
                collector.set_seed(s)  # every worker's env, from (seed, iteration)
                torch.manual_seed(s)
            batch = next(iterator)
            batch = batch.reshape(-1, batch.shape[-1])  # [copies, T], whatever the collector
            t1 = time.perf_counter()
            metrics = {"iteration": it + 1}
            if online:
                gradient, metrics["train/reward_mean"] = online_gradient(batch, gpomdp)
            else:
                gradient, out, batch_metrics = batch_gradient(batch, it, loss, replay, optimizers)
                metrics.update(batch_metrics)
                if critic is not None:
                    fit_critic(critic, optimizers.get("critic"), out, cfg, generator)
            stats = update(function, gradient, it)
            if online:
                gpomdp.restart()
            collector.update_policy_weights_()
            t2 = time.perf_counter()
            state.iteration, state.env_steps = it + 1, state.env_steps + batch.numel()
            metrics.update({f"train/{k}": v for k, v in stats.items()})
            metrics.update(
                {
                    "train/env_steps": state.env_steps,
                    "time/collect_s": t1 - t0,
                    "time/update_s": t2 - t1,
                }
            )
            if (
                optimum is not None
                or state.iteration % cfg.eval.every == 0
                or state.iteration == a.iterations
            ):
                metrics.update(evaluate_iteration(actor, cfg, optimum, state))
                metrics["time/eval_s"] = time.perf_counter() - t2
            state.history.append(metrics)
            for k, v in metrics.items():
                if k != "iteration" and v is not None:
                    logger.log_scalar(k, float(v), step=state.iteration)
            bar.update(1)
            bar.set_postfix(
                ret=f"{metrics.get('train/return_mean', metrics.get('train/reward_mean')):.3g}",
                kernels=function.num_kernels,
            )
            if state.iteration % cfg.checkpoint_every == 0:
                checkpoint()
            if stop["requested"]:
                interrupted = True
                break
    bar.close()
    collector.shutdown()
    path = checkpoint()
    final = evaluate_policy(actor, cfg)
    summary = {
        "eval_return": final["return"],
        "eval_episode_length": final["episode_length"],
        "iterations": state.iteration,
        "env_steps": state.env_steps,
        "wall_time_s": state.wall_time_s,
        "num_kernels": function.num_kernels,
        "checkpoint": str(path),
        "interrupted": interrupted,
        "eval": final,
    }
    if cfg.env.name == "mountain_car":
        summary.update(
            {
                "eval_steps_to_goal": final.get("steps_to_goal"),
                "optimal_steps": optimum,
                "near_optimal_iteration": state.near_optimal.get("eval"),
                "near_optimal_iteration_stochastic": state.near_optimal.get("eval_stochastic"),
            }
        )
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if cfg.plots:
        plot_learning_curve(
            state.history, run_dir / "learning_curve.png", f"{cfg.env.name}, seed {cfg.seed}"
        )
        if batch is not None:
            dims, names = (0, 1), None
            if isinstance(env, envs.PortfolioEnv):
                dims, names = (1, 0), ("position A", "volatility v")
            elif isinstance(env, envs.MountainCarEnv):
                names = ("position x", "velocity v")
            plot_policy_slice(
                actor, batch, None if out is None else out["gradient"], run_dir, dims, names
            )
    return final["return"]
