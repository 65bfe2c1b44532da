"""Learners: each algorithm behind one interface, ``update(batch, iteration) -> metrics``.

The training loop (``kernel_rl.run.loop``) only collects a batch, hands it to the run's learner and
runs its callbacks; what an algorithm does with a batch is its learner's:

- ``BatchLearner`` (``algorithm=batch``, §3): judge the last step by this batch's returns (the
  adaptive trust region; with ``reject_worse``, undo a step that made things worse, and stop
  there), add any exploration bonus to the batch's rewards, fit the critic, form the
  functional gradient of the batch (and of the stored batches, importance-weighted), step f
  and any parametric part (``algorithm.epochs`` times, each step re-solved on the batch),
  store the batch; the seconds of each phase are ``time/<phase>_s`` metrics (critic,
  gradient, direction, step, compression, parametric; the optimizer's of its last step);
- ``OnlineLearner`` (``algorithm=online``, Algorithm 1): run GPOMDP's eligibility traces over
  the batch's steps, then step f along the estimate; episodes carry over from batch to batch.

A learner declares how its batches are collected (``steps_per_batch``, ``reset_each_batch``),
the config rules of its algorithm (``check``) and the metric a progress bar shows
(``progress_key``). Learners register under their ``name`` (``LEARNERS``: ``algorithm.name``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase

from kernel_rl.gradient import FunctionalGradient, require
from kernel_rl.objectives import Critic, FunctionalReinforceLoss, OnlineGPOMDP
from kernel_rl.objectives.exploration import DensityBonus
from kernel_rl.optim import Direction, StepRule
from kernel_rl.policy import policy_of
from kernel_rl.registry import Registry
from kernel_rl.rkhs.design import Design
from kernel_rl.run.evaluation import first_episode_mask
from kernel_rl.timing import Stopwatch

if TYPE_CHECKING:
    from kernel_rl.run.builders import Parts

__all__ = ["Learner", "BatchLearner", "OnlineLearner", "LEARNERS", "episodes_mask", "chronological"]

LEARNERS: Registry[Learner] = Registry("algorithm")


def episodes_mask(done: torch.Tensor, episodes: str, keep_tail: bool) -> torch.Tensor:
    """[B, T] mask of the steps that feed the gradient: each row's first episode
    (``episodes="first"``), or every complete episode (``"all"``), plus the row's unfinished
    tail when ``keep_tail`` (a critic bootstraps it)."""
    done = done.reshape(done.shape[0], done.shape[1])
    if episodes == "first":
        return first_episode_mask(done)
    if keep_tail:
        return torch.ones_like(done, dtype=torch.bool)
    ended_later = done.flip(1).long().cumsum(1).flip(1) > 0  # a done at this step or later
    return ended_later


def chronological(replay) -> list[TensorDictBase]:
    """The stored batches, oldest first (the ring buffer's order depends on where it wrapped)."""
    return sorted(replay.storage, key=lambda b: int(b["collector", "iteration"].reshape(-1)[0]))


class Learner:
    """One algorithm's update from a collected batch [B, T] of the run's ``Parts``."""

    name: ClassVar[str]
    #: the collector resets every env copy at each batch (else episodes carry over)
    reset_each_batch: ClassVar[bool] = True
    #: the training metric a progress bar shows
    progress_key: ClassVar[str] = "train/return_mean"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        LEARNERS.add(cls)

    def __init__(self, cfg: DictConfig, parts: Parts):
        self.cfg, self.parts = cfg, parts

    @classmethod
    def steps_per_batch(cls, cfg: DictConfig) -> int:
        """Steps per env copy in each collected batch."""
        return int(cfg.env.max_steps)

    #: what produces its functional gradients, and the optional fields they hold
    gradient_producer: ClassVar[str] = "FunctionalReinforceLoss"
    provides: ClassVar[frozenset[str]] = FunctionalReinforceLoss.provides

    @classmethod
    def check(cls, cfg: DictConfig, direction: Direction, step: StepRule) -> None:
        """ValueError naming the keys of a combination this algorithm cannot honour; the base
        refuses a direction or step rule that needs a gradient field the algorithm's producer
        lacks."""
        producer = f"algorithm={cfg.algorithm.name}'s {cls.gradient_producer}"
        for key, strategy in (("direction", direction), ("step", step)):
            require(strategy.needs, cls.provides, f"algorithm.{key}={strategy.name}", producer)

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        """Learn from ``batch`` [B, T] (collected at ``iteration``); returns ``train/*``
        metrics. Raises ``FloatingPointError`` with f unchanged on a non-finite update."""
        raise NotImplementedError


class BatchLearner(Learner):
    """§3: the batch functional policy gradient (see the module docstring): judge the last
    step by this batch, then (unless rejected) fit the critic, step f and any parametric part."""

    name = "batch"

    @classmethod
    def check(cls, cfg: DictConfig, direction: Direction, step: StepRule) -> None:
        super().check(cfg, direction, step)
        if step.observes and cfg.env.batch_size < 2:
            raise ValueError(
                f"env.batch_size={cfg.env.batch_size} with algorithm.reject_worse="
                f"{cfg.algorithm.reject_worse}, algorithm.step={step.name}: judging a step "
                "compares the returns of >= 2 episodes per batch; set env.batch_size >= 2, or "
                "algorithm.reject_worse=false and a step that does not adapt"
            )

    def fit_critic(self, critic: Critic, batch: TensorDictBase) -> tuple[dict, Design | None]:
        """Fitted TD(lambda) / MC: ``critic.sweeps`` rounds of (value targets with the current
        critic, regression on them), on ``batch`` and the last ``critic.stored_batches`` stored
        ones (§5: the value function refitted on this and the stored batches; their targets
        follow the old policies' actions, a bias traded for the variance of one batch). Each
        round draws its own basis (``critic.basis=fresh``), or all rounds refit one design: a
        random draw (``shared``) or the policy's basis (``policy``: the iteration's design,
        returned for the direction to reuse; else None)."""
        parts, c = self.parts, self.cfg.critic
        stored = chronological(parts.replay)
        batches = [*stored[max(0, len(stored) - c.stored_batches) :], batch]
        mse, refit, design = float("nan"), None, None
        for _ in range(c.sweeps):
            pairs = [parts.loss.value_targets(b) for b in batches]
            obs, target = (torch.cat(x) for x in zip(*pairs, strict=True))
            if refit is None or c.basis == "fresh":
                if c.basis == "policy" and c.name == "kernel":
                    policy = policy_of(parts.actor)
                    design = parts.optimizer.design(
                        policy.features(obs.to(policy.function.centres.dtype))
                    )
                # a fresh basis is fitted once: its design is streamed, not held
                refit = critic.fitter(obs, parts.generator, design, hold=c.basis != "fresh")
            mse = refit(target)
        return {"train/loss_critic": mse}, design

    def add_bonus(self, bonus: DensityBonus, batch: TensorDictBase) -> dict[str, float]:
        """Add the exploration bonus of each step's next state to the batch's reward (in
        place), then count the batch's visits (``exploration=density``)."""
        policy = policy_of(self.parts.actor)
        obs = batch["next", "observation"]
        z = policy.features(obs.reshape(-1, obs.shape[-1]).to(policy.function.centres.dtype))
        r_int = bonus(z)
        reward = batch["next", "reward"]
        batch["next", "reward"] = reward + r_int.reshape(reward.shape).to(reward.dtype)
        mask = batch["collector", "mask"].reshape(-1)
        bonus.update_(z[mask])
        return {"train/bonus_mean": float(r_int[mask].mean()) if bool(mask.any()) else 0.0}

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        parts, a = self.parts, self.cfg.algorithm
        batch.set(
            ("collector", "mask"),
            episodes_mask(batch["next", "done"], a.episodes, parts.critic is not None),
        )
        batch.set(
            ("collector", "iteration"), torch.full(batch.shape, iteration, device=batch.device)
        )
        # the last step is judged first: a rejected policy's batch fits no critic
        first = first_episode_mask(batch["next", "done"])  # one episode per row: the start law's
        returns = torch.where(first, batch["next", "reward"].reshape(first.shape), 0).sum(1)
        judged = parts.optimizer.observe(returns)
        metrics = {f"train/{k}": v for k, v in judged.items()}
        mask = batch["collector", "mask"]
        reward = torch.where(mask, batch["next", "reward"].reshape(mask.shape), 0)
        episodes = max(1, int((batch["next", "done"].reshape(mask.shape) & mask).sum()))
        metrics.update(
            {"train/return_mean": float(reward.sum() / episodes), "train/episodes": episodes,
             "train/used_steps": int(mask.sum())}
        )  # fmt: skip
        if parts.bonus is not None:  # after the judging, which reads the env's reward
            metrics.update(self.add_bonus(parts.bonus, batch))
        if judged.get("rejected"):  # the last step made things worse: undo it, draw again
            parts.snapshot.restore(parts.actor)
            return {**metrics, "train/eta": 0.0}
        watch, design = Stopwatch(self.cfg.device), None
        if parts.critic is not None:
            with watch("critic"):
                fitted, design = self.fit_critic(parts.critic, batch)
                metrics.update(fitted)
        if parts.optimizer.step_rule.reject_worse:
            parts.snapshot.save(parts.actor)  # the policy this step starts from
        stored = chronological(parts.replay)
        batches = [*stored[max(0, len(stored) - a.reuse_batches) :], batch]
        for b in batches:
            parts.loss.value_estimator(b)  # advantages from the fitted critic, kept for every epoch
        anchor, epochs = None, 0
        while epochs < a.epochs:
            with watch("gradient"):
                outs = [parts.loss(b) for b in batches]
                gradient = FunctionalGradient.average([o["gradient"] for o in outs])
            if a.epochs > 1 and anchor is None:  # the epochs share one design and one anchor
                anchor = (gradient.field("outputs").double(), float(a.max_total_kl))
                if design is None and not parts.optimizer.basis.own_centres:
                    dtype = policy_of(parts.actor).function.centres.dtype
                    design = parts.optimizer.design(gradient.centres.to(dtype))
            # raises, f unchanged, on a non-finite update
            step = parts.optimizer.step(gradient, design, anchor if epochs > 0 else None)
            if epochs > 0 and step["eta"] == 0.0:
                break  # at the total radius, or no longer improving the surrogate
            stats, epochs = step, epochs + 1
            if "policy" in parts.optimizers:
                with watch("parametric"):
                    parts.optimizers["policy"].zero_grad()
                    (sum(o["loss_objective"] for o in outs) / len(outs)).backward()
                    parts.optimizers["policy"].step()
        parts.replay.extend([batch])  # only batches whose update went through are stored
        parts.last_gradient = outs[-1]["gradient"]
        return {
            **metrics,
            **watch.metrics(),
            **parts.optimizer.timings.metrics(),
            **{f"train/{k}": v for k, v in stats.items()},
            "train/epochs": epochs,
            "train/entropy": float(outs[-1]["entropy"]),
            "train/ess": float(outs[-1]["ess"]),
        }


class OnlineLearner(Learner):
    """Algorithm 1: online GPOMDP with eligibility traces, a step every ``update_every`` steps."""

    name = "online"
    reset_each_batch = False
    progress_key = "train/reward_mean"

    def __init__(self, cfg: DictConfig, parts: Parts):
        super().__init__(cfg, parts)
        # the traces hold, per env copy, this batch's steps and those of its episode in progress
        # (at most env.max_steps, the episode limit), carried over by ``restart``
        capacity = cfg.env.batch_size * (self.steps_per_batch(cfg) + cfg.env.max_steps)
        self.gpomdp = OnlineGPOMDP(
            parts.actor, cfg.env.batch_size, cfg.algorithm.trace_decay, capacity
        )

    @classmethod
    def steps_per_batch(cls, cfg: DictConfig) -> int:
        return int(cfg.algorithm.update_every)

    gradient_producer = "OnlineGPOMDP (Algorithm 1: kernels and coefficients only)"
    provides = OnlineGPOMDP.provides

    @classmethod
    def check(cls, cfg: DictConfig, direction: Direction, step: StepRule) -> None:
        super().check(cfg, direction, step)
        a = cfg.algorithm
        if a.baseline != "none":
            raise ValueError(
                f"algorithm.baseline={a.baseline} with algorithm=online: Algorithm 1 weights its "
                "eligibility traces by the raw reward; set algorithm.baseline=none"
            )
        if a.reject_worse:
            raise ValueError("algorithm.reject_worse needs algorithm=batch (online has no batches)")
        if cfg.critic.name != "none":
            raise ValueError(
                f"critic={cfg.critic.name} with algorithm=online: the online algorithm "
                "(Algorithm 1) has no critic baseline; use algorithm=batch or critic=none"
            )

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        for t in range(batch.shape[-1]):
            self.gpomdp.step(batch[:, t])
        stats = self.parts.optimizer.step(self.gpomdp.gradient())
        self.gpomdp.restart()
        return {
            **{f"train/{k}": v for k, v in stats.items()},
            "train/reward_mean": float(batch["next", "reward"].mean()),
        }
