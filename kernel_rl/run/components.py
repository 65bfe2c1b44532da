"""The components of a run, built once from a validated config: the env, the actor, the learner
(which builds its own loss, critics, optimisers and replay store), the collector that feeds it,
the logger and the evaluation."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor
from torchrl.record.loggers import Logger

from kernel_rl.noise import FunctionNoise
from kernel_rl.run.builders import make_actor, make_env, make_evaluator, make_noise
from kernel_rl.run.collectors import COLLECTORS
from kernel_rl.run.evaluation import Evaluator
from kernel_rl.run.learners import LEARNERS, Learner
from kernel_rl.run.loggers import LOGGERS

__all__ = ["Components", "build"]


@dataclass
class Components:
    """Everything a run is made of, built once by ``build``."""

    env: EnvBase
    actor: ProbabilisticActor
    learner: Learner  # the algorithm, with the parts it owns
    collector: Any
    batches: Any  # iter(collector)
    logger: Logger
    evaluator: Evaluator
    started: float = 0.0
    last_batch: Any = None
    noise: FunctionNoise | None = None  # state-dependent sampling noise (policy.noise=function)


def build(cfg: DictConfig, run_dir: Path) -> Components:
    """Build every part of a run from a validated config (torch's seed set by the caller: the
    parametric parts and an MLP critic draw their initial weights in this order)."""
    started = time.perf_counter()
    env = make_env(cfg)
    actor = make_actor(cfg, env)
    cls = LEARNERS.get(cfg.algorithm.name)
    learner = cls(cfg, actor, env, run_dir)
    frames = cfg.env.batch_size * cls.steps_per_batch(cfg)
    noise = make_noise(cfg, actor)
    behaviour = learner.behaviour(actor if noise is None else TensorDictSequential(actor, noise))
    collector = COLLECTORS.get(cfg.collector.name).make(
        cfg, env, behaviour, frames, reset_each=cls.resets_each_batch(cfg)
    )
    return Components(
        env=env,
        actor=actor,
        learner=learner,
        collector=collector,
        batches=iter(collector),
        logger=LOGGERS.get(cfg.logger.name).make(cfg, run_dir),
        evaluator=make_evaluator(cfg),
        started=started,
        noise=noise,
    )
