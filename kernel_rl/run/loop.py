"""The training loop: collect a batch -> the learner's ``update`` -> the callbacks.

``run(cfg)`` is what ``train.py`` calls under Hydra; it also runs from Python on a config built
from ``kernel_rl.run.schemas.TrainConfig``. What an algorithm does with a batch is its learner's
(``kernel_rl.run.learners``); evaluation, logging, progress, checkpoints and early stopping are
callbacks (``kernel_rl.run.callbacks``). Each iteration reseeds torch from (seed, iteration),
and the env too where the collector resets it (else the checkpoint holds the episodes in
progress: ``kernel_rl.run.episodes``), so a run stopped after iteration k and resumed from its
checkpoint (``kernel_rl.run.resume``) ends with the same policy as an uninterrupted one. The run
directory's lock, storage faults, stop signals and threads are ``kernel_rl.run.rundir``'s.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch.profiler import record_function
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import policy_of
from kernel_rl.run.callbacks import check_finite, default_callbacks
from kernel_rl.run.checkpoint import FILENAME, NonFiniteState, TrainState
from kernel_rl.run.components import Components, build
from kernel_rl.run.loggers import LOGGERS
from kernel_rl.run.plots import plot_learning_curve, plot_policy_slice
from kernel_rl.run.resume import checkpoint, cut_logs, restore
from kernel_rl.run.rundir import (
    STORAGE_FAULTS,
    graceful_stop,
    never_checkpointed,
    owned_dir,
    size_threads,
    storage_faults,
)
from kernel_rl.run.validation import validate

__all__ = ["run", "train_iteration", "Loop"]


def iteration_seed(seed: int, iteration: int) -> int:
    return (seed * 1_000_003 + iteration) % (2**31)


def train_iteration(components: Components, cfg: DictConfig, state: TrainState) -> dict:
    """One iteration: seed torch from (seed, iteration), and the envs too for a learner that
    resets them at each batch (else at the first: its episodes run on, and a checkpoint holds
    them), collect, the learner's update, sync the collector's copy of the policy."""
    it, learner = state.iteration, components.learner
    t0 = time.perf_counter()
    s = iteration_seed(cfg.seed, it)
    if learner.resets_each_batch(cfg) or it == 0:
        components.collector.set_seed(s)  # every worker's env, from (seed, iteration)
    torch.manual_seed(s)
    if components.noise is not None:  # this batch's exploration functions, one per env copy
        components.noise.redraw_(iteration_seed(cfg.seed, it))
    with record_function("step/collect"):
        batch = next(components.batches)
    batch = components.last_batch = batch.reshape(-1, batch.shape[-1])  # [copies, T]
    learner.fit(batch["observation"], first=it == 0)
    t1 = time.perf_counter()
    metrics = learner.update(batch, it)
    components.collector.update_policy_weights_()
    t2 = time.perf_counter()
    state.iteration, state.env_steps = it + 1, state.env_steps + batch.numel()
    metrics.update(
        {"iteration": state.iteration, "train/env_steps": state.env_steps,
         "time/collect_s": t1 - t0, "time/update_s": t2 - t1}
    )  # fmt: skip
    return metrics


def finish(
    components: Components, cfg: DictConfig, state: TrainState, path: Path, interrupted: bool,
    stop: dict[str, bool],
) -> float:  # fmt: skip
    """Final evaluation, summary.json and the PNGs; returns the final evaluation's
    ``eval.objective`` (the return, or the discounted return). A stop requested during the
    evaluation (``stop``) is recorded as ``interrupted``; a non-finite figure raises
    ``FloatingPointError`` (the checkpoint at ``path`` is the last good state) and writes no
    summary."""
    final = components.evaluator(components.actor)
    task, run_dir = components.evaluator.task, path.parent
    interrupted = interrupted or stop["requested"]
    summary = {
        "eval_return": final["return"], "eval_episode_length": final["episode_length"],
        "iterations": state.iteration, "env_steps": state.env_steps,
        "wall_time_s": state.wall_time_s,
        "num_kernels": policy_of(components.actor).function.num_kernels,
        "threads": torch.get_num_threads(),
        "checkpoint": str(path), "interrupted": interrupted, "eval": final, **task.reference,
        **task.summary(final),
    }  # fmt: skip
    if task.near_optimal_key is not None:
        summary["near_optimal_iteration"] = state.near_optimal.get("eval")
        summary["near_optimal_iteration_stochastic"] = state.near_optimal.get("eval_stochastic")
    check_finite(summary, f"the final evaluation (the last good state is in {path})")
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    pngs: list[Path] = []
    if cfg.plots:
        title = f"{cfg.env.name}, seed {cfg.seed}"
        pngs.append(plot_learning_curve(state.history, run_dir / "learning_curve.png", title))
        if components.last_batch is not None:
            pngs += plot_policy_slice(
                components.actor, components.last_batch, components.learner.last_gradient, run_dir,
                task.plot_dims, task.plot_names,
            )  # fmt: skip
    LOGGERS.get(cfg.logger.name).close(components.logger, [path, run_dir / "summary.json", *pngs])
    return final[cfg.eval.objective]


@dataclass
class Loop:
    """A running loop as its callbacks see it (``kernel_rl.run.callbacks.LoopView``): the config,
    the components, the train state, where the checkpoint goes (``save``), and ``stopped`` (a
    callback ends the run by setting it); ``wall0`` the wall seconds of the run before this
    process (a resumed run's)."""

    cfg: DictConfig
    components: Components
    state: TrainState
    path: Path
    wall0: float
    stopped: bool = False

    def save(self) -> Path:
        return checkpoint(self.components, self.cfg, self.state, self.wall0, self.path)


def run(
    cfg: DictConfig,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None = None,
) -> float:
    """Train a kernel policy as the config says; returns the final evaluation's
    ``eval.objective`` (default: its return). ``on_iteration(actor, state)``, if given, is
    called after every iteration (its metrics logged, ``state.env_steps`` counted), e.g. by a
    benchmark that evaluates the policy in its own loop; it must not change the actor."""
    cfg = validate(cfg)
    size_threads(cfg)
    with owned_dir(cfg) as run_dir, storage_faults(run_dir):
        return _train(cfg, run_dir, on_iteration)


def _train(
    cfg: DictConfig,
    run_dir: Path,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None,
) -> float:
    torch.manual_seed(cfg.seed)
    components = build(cfg, run_dir)
    try:
        return _iterate(cfg, components, run_dir, on_iteration)
    except OSError as err:
        if err.errno in STORAGE_FAULTS:  # its buffered rows would fail again at exit, raw
            LOGGERS.get(cfg.logger.name).discard(components.logger)
        raise


def _iterate(
    cfg: DictConfig,
    components: Components,
    run_dir: Path,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None,
) -> float:
    state = restore(components, cfg) if cfg.resume and not never_checkpointed(cfg) else TrainState()
    cut_logs(run_dir, state.iteration)
    config = run_dir / "config.yaml"  # written whole or not at all (a kill may come any time)
    OmegaConf.save(cfg, config.with_name(".config.yaml.tmp"))
    os.replace(config.with_name(".config.yaml.tmp"), config)
    loop = Loop(cfg, components, state, run_dir / FILENAME, state.wall_time_s)
    if state.iteration == 0:  # the dir is writable and holds a checkpoint, before any training
        loop.save()
    callbacks = default_callbacks(cfg, state.iteration, on_iteration)
    with graceful_stop() as stop:
        while state.iteration < cfg.algorithm.iterations and not loop.stopped:
            try:
                metrics = train_iteration(components, cfg, state)
                for callback in callbacks:
                    callback.on_iteration(loop, metrics)
            except NonFiniteState as err:  # not savable: the last checkpoint is the good state
                raise NonFiniteState(f"{err}; the last good state is in {loop.path}") from err
            except FloatingPointError as err:  # f is unchanged: keep the last good state
                raise FloatingPointError(f"{err}; the last good state is in {loop.save()}") from err
            loop.stopped = loop.stopped or stop["requested"]
        for callback in callbacks:
            callback.on_end(loop)
        path = loop.save()  # the episodes in progress are read from the collector: before its end
        components.collector.shutdown()
        return finish(components, cfg, state, path, loop.stopped, stop)
