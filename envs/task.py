"""What evaluation, summaries and plots need to know of an env beyond its specs.

``task_of(env)`` returns the env's own ``Task`` (the project's envs define ``task()``) or a generic
one for any other env (gymnasium ids): the training code never asks which env it runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["Task", "task_of"]


@dataclass
class Task:
    """An env's evaluation knowledge.

    Attributes:
        deterministic: reset and step are deterministic (a fixed start, no noise), so one greedy
            episode tells all that ``eval.episodes`` identical ones would.
        reference: reference figures of the task (e.g. ``{"optimal_steps": 102}``).
        plot_dims, plot_names: the two observation coordinates of the policy heat-map.
        near_optimal_key, near_optimal_limit: an ``evaluate`` metric and the bound at or below
            which the policy counts as near-optimal (None: the task has no such notion).
        success_key: the metric of the share of episodes that succeed (e.g. ``goal_rate``): a
            near-optimal evaluation needs every episode to (None: no such metric).
    """

    deterministic: bool = False
    reference: dict = field(default_factory=dict)
    plot_dims: tuple[int, int] = (0, 1)
    plot_names: tuple[str, str] | None = None
    near_optimal_key: str | None = None
    near_optimal_limit: float | None = None
    success_key: str | None = None

    def near_optimal(self, metrics: dict) -> bool:
        """Whether an evaluation's ``metrics`` count as near-optimal: every episode succeeded
        and ``near_optimal_key`` is at most ``near_optimal_limit``."""
        if self.near_optimal_key is None or self.near_optimal_limit is None:
            return False
        value = metrics.get(self.near_optimal_key)
        if self.success_key is not None and metrics.get(self.success_key) != 1.0:
            return False
        return value is not None and value <= self.near_optimal_limit

    def metrics(self, rollout: TensorDictBase, mask: torch.Tensor, seed: int) -> dict:
        """Task metrics of a [B, T] evaluation rollout whose valid steps are ``mask``, run from
        the env seeded with ``seed`` (beyond the return and length that every env has): flat
        scalars, logged as they are."""
        return {}

    def summary(self, metrics: dict) -> dict:
        """Entries of a run's ``summary.json`` from its final ``metrics`` (structured)."""
        return {}


def task_of(env: EnvBase) -> Task:
    """The env's ``Task`` (``env.task()``), or the generic one."""
    make = getattr(env, "task", None)
    return make() if callable(make) else Task()
