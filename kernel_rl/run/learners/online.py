"""``algorithm=online`` (Algorithm 1): GPOMDP's eligibility traces over each batch's steps, then a
step of f along the estimate; episodes carry over from batch to batch."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.objectives import OnlineGPOMDP
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.base import FunctionalConfig, FunctionalLearner, strategy

__all__ = ["OnlineConfig", "OnlineLearner"]


@dataclass
class OnlineConfig(FunctionalConfig):
    """``algorithm=online`` (each key's doc and range on its field); each step's kernels are
    its own visited points (``basis: samples``)."""

    name: str = "online"
    iterations: int = 30
    gamma: float = 0.99
    direction: Any = strategy("VanillaDirection", eps=1e-8)
    step: Any = strategy("NormStep", delta=1.0)
    basis: str = "samples"
    basis_size: int = 500
    trace_decay: float = knob(0.98, "beta, the eligibility traces' decay", (0, 1, True, False))
    update_every: int = knob(50, "steps per env copy between updates of f", (0, 1e9, False, True))


class OnlineLearner(FunctionalLearner):
    """Algorithm 1: online GPOMDP with eligibility traces, a step every ``update_every`` steps."""

    name = "online"
    Config = OnlineConfig
    progress_key = "train/reward_mean"
    gradient_producer = "OnlineGPOMDP (Algorithm 1: kernels and coefficients only)"
    provides = OnlineGPOMDP.provides

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        # the traces hold, per env copy, this batch's steps and those of its episode in progress
        # (carried over by ``restart``): room for env.max_steps of it first, more if it lasts
        capacity = cfg.env.batch_size * (self.steps_per_batch(cfg) + cfg.env.max_steps)
        self.gpomdp = OnlineGPOMDP(actor, cfg.env.batch_size, cfg.algorithm.trace_decay, capacity)

    @classmethod
    def steps_per_batch(cls, cfg: DictConfig) -> int:
        return int(cfg.algorithm.update_every)

    @classmethod
    def resets_each_batch(cls, cfg: DictConfig) -> bool:
        return False  # Algorithm 1's traces run on through the episode

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "traces": self.gpomdp.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        if "traces" in state:  # (checkpoints before 2026-12-25 held none)
            self.gpomdp.load_state_dict(state["traces"])

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        for t in range(batch.shape[-1]):
            self.gpomdp.step(batch[:, t])
        gradient = self.gpomdp.gradient()
        stats = self.optimizer.step(gradient)
        self.last_gradient = gradient
        self.gpomdp.restart()
        return {
            **{f"train/{k}": v for k, v in stats.items()},
            "train/reward_mean": float(batch["next", "reward"].mean()),
        }
