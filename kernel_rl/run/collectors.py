"""The ``collector`` group's options: one class each, registered under its name.

``COLLECTORS.get(cfg.collector.name).make(cfg, env, actor, frames, reset_each)`` gives a torchrl
collector of ``frames`` steps per env copy set: ``[B, T]`` batches (``sync``), or
``[workers, B, T]`` (``multi_sync``, ``ray``). The package an option needs (``requires``) and
whether it runs the policy in the learner's process (``in_process``) are read at validation. A
new collector is one subclass plus one YAML.
"""

from __future__ import annotations

import os
import sys
from typing import Any, ClassVar

import torch
from omegaconf import DictConfig
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from kernel_rl.registry import Registry
from kernel_rl.run.builders import make_env

__all__ = ["COLLECTORS", "CollectorFactory"]

#: the ``collector`` group's options by name
COLLECTORS: Registry[CollectorFactory] = Registry("collector", package=__package__)


class CollectorFactory:
    """One ``collector`` option: ``make`` builds it."""

    name: ClassVar[str]
    #: (module, extra): the package the option imports and the pip extra that installs it
    requires: ClassVar[tuple[str, str] | None] = None
    #: it runs the policy in the learner's process (state-dependent noise needs that)
    in_process: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        COLLECTORS.add(cls)

    @classmethod
    def workers(cls, cfg: DictConfig) -> int:
        """The collecting processes, each stepping its own ``env.batch_size`` copies."""
        return int(cfg.collector.num_workers)

    @classmethod
    def make(cls, cfg: DictConfig, env: EnvBase, actor: Any, frames: int, reset_each: bool) -> Any:
        raise NotImplementedError


def _common(reset_each: bool) -> dict[str, Any]:
    """The arguments every torchrl collector here gets."""
    return dict(
        total_frames=-1, reset_at_each_iter=reset_each, auto_register_policy_transforms=False
    )


class Sync(CollectorFactory):
    """torchrl's ``Collector`` on the run's own env, in the learner's process."""

    name = "sync"
    in_process = True

    @classmethod
    def workers(cls, cfg: DictConfig) -> int:
        return 1

    @classmethod
    def make(cls, cfg: DictConfig, env: EnvBase, actor: Any, frames: int, reset_each: bool) -> Any:
        return Collector(env, actor, frames_per_batch=frames, **_common(reset_each))


class MultiSync(CollectorFactory):
    """torchrl's ``MultiSyncCollector``: ``collector.num_workers`` processes, each with its own
    env copies, their batches stacked."""

    name = "multi_sync"

    @classmethod
    def make(cls, cfg: DictConfig, env: EnvBase, actor: Any, frames: int, reset_each: bool) -> Any:
        workers = cfg.collector.num_workers
        return MultiSyncCollector(
            [lambda: make_env(cfg)] * workers,
            actor,
            frames_per_batch=frames * workers,
            cat_results="stack",
            # workers read a private copy, refreshed by update_policy_weights_() after each update:
            # the policy's fixed-capacity buffers make that in-place copy possible
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **_common(reset_each),
        )


class Ray(CollectorFactory):
    """torchrl's ``RayCollector``: ``collector.num_workers`` remote ``Collector`` objects, each
    of ``frames`` steps of its own ``env.batch_size`` copies, stacked into ``[workers, B, T]``. The
    policy reaches them through Ray's weight sync (``update_policy_weights_``); the Ray instance
    is the cluster at ``collector.ray_address``, or a local one torchrl starts and stops."""

    name = "ray"
    requires = ("ray", "distributed")

    @classmethod
    def make(cls, cfg: DictConfig, env: EnvBase, actor: Any, frames: int, reset_each: bool) -> Any:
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
