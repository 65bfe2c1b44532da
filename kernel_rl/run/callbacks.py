"""Callbacks of the training loop: what happens around each update, one object per concern.

After every iteration the loop (``kernel_rl.run.loop``) calls each callback's ``on_iteration`` in
turn with the iteration's metrics, which a callback may add to (the evaluation does), as
Stable-Baselines3's callbacks and TorchRL's trainer hooks do. ``default_callbacks`` is a run's
list: evaluate when due, record and log the metrics, show progress, checkpoint, a caller's own
hook, and stop early at the first near-optimal evaluation when asked. A callback sees the loop
through ``LoopView`` (what ``kernel_rl.run.loop.Loop`` holds), so this module does not import
the loop that calls it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from omegaconf import DictConfig
from torchrl.modules import ProbabilisticActor
from tqdm import tqdm

from kernel_rl.policy import policy_of
from kernel_rl.run.checkpoint import TrainState
from kernel_rl.run.checks import nonfinite
from kernel_rl.run.components import Components

__all__ = [
    "LoopView",
    "Callback",
    "Evaluation",
    "MetricLog",
    "Progress",
    "Checkpointing",
    "Hook",
    "EarlyStop",
    "default_callbacks",
    "check_finite",
]


def check_finite(values: Any, where: str, key: str = "") -> None:
    """FloatingPointError naming the first non-finite number in ``values`` (nested dicts and
    lists; None is a missing value, not an error)."""
    if (found := nonfinite(values, key)) is not None:
        raise FloatingPointError(f"{where}: {found[0]} = {found[1]} is not finite")


class LoopView(Protocol):
    """What a callback sees of a running loop: the config, the components, the train state, where
    the checkpoint goes (``save``), and ``stopped`` (a callback ends the run by setting it)."""

    cfg: DictConfig
    components: Components
    state: TrainState
    path: Path
    stopped: bool

    def save(self) -> Path:
        """Write the checkpoint now; returns its path."""
        ...


class Callback:
    """A hook of the training loop."""

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        """After iteration ``loop.state.iteration`` (already counted), with its metrics."""

    def on_end(self, loop: LoopView) -> None:
        """When the loop ends (done, stopped or interrupted), before the final evaluation."""


class Evaluation(Callback):
    """Every ``eval.every`` iterations and after the last: ``eval/*`` metrics (greedy unless
    ``eval.greedy=false``) and, with ``eval.stochastic``, ``eval_stochastic/*``; records the
    first near-optimal iteration of each (the task's notion: ``Task.near_optimal``)."""

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        cfg, state = loop.cfg, loop.state
        if state.iteration % cfg.eval.every and state.iteration != cfg.algorithm.iterations:
            return
        t0 = time.perf_counter()
        evaluator = loop.components.evaluator
        modes = [("eval", cfg.eval.greedy)] + (
            [("eval_stochastic", False)] if cfg.eval.stochastic else []
        )
        evaluation = {}
        for prefix, greedy in modes:
            ev = evaluator(loop.components.actor, greedy=greedy)
            evaluation.update({f"{prefix}/{k}": v for k, v in ev.items()})
            if evaluator.task.near_optimal(ev) and state.near_optimal.get(prefix) is None:
                state.near_optimal[prefix] = state.iteration
        check_finite(evaluation, f"the evaluation after iteration {state.iteration}")
        metrics.update(evaluation)
        metrics["time/eval_s"] = time.perf_counter() - t0


class MetricLog(Callback):
    """The metrics into the train state's history and the run's logger."""

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        loop.state.history.append(metrics)
        for k, v in metrics.items():
            if k != "iteration" and v is not None:
                loop.components.logger.log_scalar(k, float(v), step=loop.state.iteration)


class Progress(Callback):
    """A tqdm bar of the iterations with the learner's progress metric and f's kernels."""

    def __init__(self, cfg: DictConfig, start: int):
        self.bar = tqdm(
            total=cfg.algorithm.iterations, initial=start, disable=not cfg.logger.progress,
            desc="train",
        )  # fmt: skip

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        ret = metrics.get(loop.components.learner.progress_key, math.nan)
        self.bar.update(1)
        self.bar.set_postfix(
            ret=f"{ret:.3g}", kernels=policy_of(loop.components.actor).function.num_kernels
        )

    def on_end(self, loop: LoopView) -> None:
        self.bar.close()


class Checkpointing(Callback):
    """A checkpoint after the first iteration and every ``every`` iterations (and always at the
    end, by the loop): a run killed at any time after its first iteration resumes."""

    def __init__(self, every: int):
        self.every = every

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        if loop.state.iteration % self.every == 0 or loop.state.iteration == 1:
            loop.save()


class Hook(Callback):
    """A caller's ``fn(actor, state)`` after every iteration (e.g. a benchmark's own
    evaluation loop); it must not change the actor."""

    def __init__(self, fn: Callable[[ProbabilisticActor, TrainState], None]):
        self.fn = fn

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        self.fn(loop.components.actor, loop.state)


class EarlyStop(Callback):
    """Ends the run after the first near-optimal greedy evaluation (``eval.stop_near_optimal``)."""

    def on_iteration(self, loop: LoopView, metrics: dict[str, Any]) -> None:
        if loop.state.near_optimal.get("eval") is not None:
            loop.stopped = True


def default_callbacks(
    cfg: DictConfig,
    start: int,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None = None,
) -> list[Callback]:
    """A run's callbacks, in the order they act on an iteration."""
    callbacks: list[Callback] = [Evaluation(), MetricLog(), Progress(cfg, start)]
    if on_iteration is not None:  # before the checkpoint: what it records is in that state
        callbacks.append(Hook(on_iteration))
    callbacks.append(Checkpointing(cfg.checkpoint_every))
    if cfg.eval.stop_near_optimal:
        callbacks.append(EarlyStop())
    return callbacks
