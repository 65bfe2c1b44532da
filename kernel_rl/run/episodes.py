"""Episodes in progress across a checkpoint.

A learner whose episodes run on from batch to batch (``resets_each_batch`` false: the online
GPOMDP) stops mid-episode at every checkpoint. To resume exactly, the checkpoint holds what the
next batch steps on from: the env copies' state (``BatchedTorchEnv.episode_state``: positions,
step counters, the generator) and the collector's current step (its carrier: the observations
and done flags the next action is taken on). torch's generator is reseeded from (seed,
iteration) at every batch by the loop, so it needs no saving.

Where that state cannot be had (a gymnasium env, whose state is its own; collectors in other
processes), nothing is saved and a resume warns that the interrupted episodes restart from a
reset: the resumed run is then not bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import warnings
from typing import Any

from tensordict import TensorDictBase
from torchrl.collectors import Collector

from kernel_rl.envs import BatchedTorchEnv

__all__ = ["load_episodes", "save_episodes"]


def _savable(env: Any, collector: Any) -> bool:
    """Whether the episodes of ``env`` stepped by ``collector`` can be saved: a project env that
    names its state, stepped in this process by torchrl's ``Collector``."""
    return (
        isinstance(env, BatchedTorchEnv)
        and env.state_names is not None
        and type(collector) is Collector
        and getattr(collector, "env", None) is env
    )


def save_episodes(env: Any, collector: Any, carries_over: bool) -> dict[str, Any] | None:
    """The episodes in progress of a learner whose episodes carry over (``carries_over``), for
    the checkpoint; None where they restart anyway or cannot be saved."""
    if not carries_over or not _savable(env, collector):
        return None
    carrier: TensorDictBase = collector._carrier  # torchrl keeps the next step's input here
    return {"env": env.episode_state(), "carrier": carrier.clone()}


def load_episodes(
    env: Any, collector: Any, saved: dict[str, Any] | None, carries_over: bool
) -> None:
    """Continue the episodes ``save_episodes`` saved; where there are none to continue (the
    checkpoint holds none, or this env and collector cannot take them), warn that the
    interrupted episodes restart."""
    if not carries_over:
        return
    if saved is None or not _savable(env, collector):
        warnings.warn(
            "resume: the env copies' episodes in progress were not saved with the checkpoint "
            "(a gymnasium env or a collector in other processes keeps its state to itself); "
            "they restart from a reset, so the resumed run is not bit-identical to an "
            "uninterrupted one",
            stacklevel=2,
        )
        return
    env.load_episode_state(saved["env"])
    carrier: TensorDictBase = collector._carrier
    step = saved["carrier"]
    carrier.update(step if carrier.device is None else step.to(carrier.device))
