"""``algorithm=batch`` (§3): the batch functional policy gradient, with its critic and replay store.

Each iteration: judge the last step by this batch's returns (the adaptive trust region; with
``reject_worse``, undo a step that made things worse, and stop there), add any exploration bonus
to the batch's rewards, fit the critic (§5), form the functional gradient of the batch (and of
the stored batches, importance-weighted) with ``FunctionalReinforceLoss``, step f and any
parametric part (``algorithm.epochs`` times, each step re-solved on the batch), store the batch.
The seconds of each phase are ``time/<phase>_s`` metrics (critic, gradient, direction, step,
compression, parametric; the optimizer's of its last step).

The learner builds and owns its loss, its critic (the ``critic`` group) and their optimisers,
the exploration bonus (the ``exploration`` group), the replay store of whole batches and the
snapshot a rejected step is undone from; a checkpoint holds all of them (``state_dict``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import ListStorage, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.gradient import FunctionalGradient
from kernel_rl.objectives import Critic, FunctionalReinforceLoss, KernelRidgeCritic, MLPCritic
from kernel_rl.objectives.advantage import BASELINES, RETURNS
from kernel_rl.objectives.critic import CRITICS
from kernel_rl.objectives.reinforce import IMPORTANCE
from kernel_rl.optim import make_basis
from kernel_rl.policy import policy_of
from kernel_rl.rkhs.design import Design
from kernel_rl.rkhs.kernels import Kernel
from kernel_rl.run.builders import make_bonus, make_critic, make_loss
from kernel_rl.run.checkpoint import PolicySnapshot
from kernel_rl.run.checks import choices
from kernel_rl.run.evaluation import first_episode_mask
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.base import (
    FunctionalConfig,
    FunctionalLearner,
    build_strategies,
    load_optimizer,
)
from kernel_rl.timing import Stopwatch

__all__ = ["BatchConfig", "BatchLearner", "chronological", "episodes_mask"]


@dataclass
class BatchConfig(FunctionalConfig):
    """``algorithm=batch`` (each key's doc and range on its field). ``epochs`` > 1 is the
    function-space analogue of PPO's epochs: each step after the first re-solves the direction
    on the batch with per-step importance ratios, within the step's radius and, from the policy
    the batch's first step started from, within ``max_total_kl`` (it needs a KL step and
    ``importance=per_step``); ``reuse_batches`` stored batches join by importance weights."""

    name: str = "batch"
    returns: str = knob("reward_to_go", "total | discounted_reward_to_go | reward_to_go")
    baseline: str | None = knob(None, "none | mean | reference | critic (null: critic with a "
                                "critic option, else mean)")  # fmt: skip
    episodes: str = knob("all", "first (each row's first episode) | all (every complete one)")
    normalize_advantage: bool = knob(False, "standardise the advantages over the batch")
    entropy_coef: float = knob(0.0, "the entropy bonus's weight (beyond 1e6 it overflows)",
                               (0, 1e6, True, True))  # fmt: skip
    reject_worse: bool = knob(True, "undo a step after which the return fell by > 1 SE")
    reuse_batches: int = knob(0, "stored batches whose importance-weighted gradient joins",
                              (0, 1000, True, True))  # fmt: skip
    importance: str = knob("self_normalized", "none | plain | clip | self_normalized | per_step")
    importance_clip: float = knob(10.0, "the clip of the importance ratios",
                                  (0, math.inf, False, False))  # fmt: skip
    epochs: int = knob(1, "trust-region steps per batch", (1, 1000, True, True))
    max_total_kl: float = knob(1.0, "the KL radius of all epochs from the batch's first policy",
                               (0, math.inf, False, False))  # fmt: skip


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


def chronological(replay: ReplayBuffer) -> list[TensorDictBase]:
    """The stored batches, oldest first (the ring buffer's order depends on where it wrapped)."""
    return sorted(replay.storage, key=lambda b: int(b["collector", "iteration"].reshape(-1)[0]))


#: the kernel critic's bases (``critic.basis``)
CRITIC_BASES = ("fresh", "shared", "policy")


class BatchLearner(FunctionalLearner):
    """§3: the batch functional policy gradient (see the module docstring): judge the last
    step by this batch, then (unless rejected) fit the critic, step f and any parametric part."""

    name = "batch"
    Config = BatchConfig
    uses = ("compression", "critic", "exploration")
    gradient_producer = "FunctionalReinforceLoss"
    provides = FunctionalReinforceLoss.provides

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        a = cfg.algorithm
        if a.baseline == "reference" and "reference_reward" not in env.observation_spec.keys():
            raise ValueError(
                f"algorithm.baseline=reference needs an env that writes 'reference_reward' (a "
                f"reference strategy's reward on the same exogenous inputs); env.name="
                f"{cfg.env.name} does not (the portfolio env does)"
            )
        self.critic: Critic | None = make_critic(cfg, env)  # (before anything else draws)
        super().__init__(cfg, actor, env, run_dir)
        self.loss = make_loss(cfg, actor, self.critic)
        #: the parametric part's (and the Gaussian log-std's) and the MLP critic's optimisers
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        if params := [p for p in actor.parameters() if p.requires_grad]:
            self.optimizers["policy"] = torch.optim.Adam(params, lr=cfg.policy.parametric_lr)
        if isinstance(self.critic, MLPCritic):
            self.optimizers["critic"] = self.critic.optimizer
        self.generator = torch.Generator().manual_seed(cfg.seed + 1)  # the critic's basis draws
        self.replay = ReplayBuffer(storage=ListStorage(self.stored_batches(cfg) + 1))
        self.snapshot = PolicySnapshot()  # the policy the last step started from
        self.bonus = make_bonus(cfg, env)

    @classmethod
    def updates_per_batch(cls, cfg: DictConfig) -> int:
        return int(cfg.algorithm.epochs)

    @classmethod
    def stored_batches(cls, cfg: DictConfig) -> int:
        return max(cfg.algorithm.reuse_batches, cfg.critic.stored_batches)

    @classmethod
    def fill_defaults(cls, cfg: DictConfig) -> None:
        """``algorithm.baseline: null`` is the critic's with a critic, else the batch mean."""
        super().fill_defaults(cfg)
        if cfg.algorithm.baseline is None:
            cfg.algorithm.baseline = "critic" if CRITICS.chosen(cfg.critic.name) else "mean"

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        a, x = cfg.algorithm, cfg.critic
        choices("algorithm.returns", a.returns, RETURNS)
        choices("algorithm.baseline", a.baseline, BASELINES)
        choices("algorithm.episodes", a.episodes, ("first", "all"))
        choices("algorithm.importance", a.importance, IMPORTANCE)
        _, step = build_strategies(cfg, cls.provides, cls.gradient_producer)
        basis = make_basis(a.basis, a.basis_size)
        if a.epochs > 1 and not (step.needs_fisher and a.importance == "per_step"):
            raise ValueError(
                f"algorithm.epochs={a.epochs} with algorithm.step={step.name}, algorithm."
                f"importance={a.importance}: the steps after a batch's first are taken within a "
                "KL trust region (algorithm/step=kl or kl_adaptive), on per-step importance "
                "ratios (a trajectory's ratio collapses after one step): set "
                "algorithm.importance=per_step"
            )
        choices("critic.basis", x.basis, CRITIC_BASES)
        if x.name == "kernel" and x.basis == "policy" and basis.own_centres:
            raise ValueError(
                f"critic.basis=policy with algorithm.basis={a.basis}: the policy's direction has "
                "no basis of its own there (it is g itself); use critic.basis=fresh or shared, "
                "or algorithm.basis=batch, grid or auto"
            )
        if not CRITICS.chosen(x.name) and x.advantage == "gae":
            raise ValueError(
                "critic.advantage=gae with critic.name=none: GAE reads a critic's values; "
                "choose critic=kernel | mlp, or critic.advantage=mc"
            )
        if (a.baseline == "critic") != CRITICS.chosen(x.name):
            raise ValueError(
                f"algorithm.baseline={a.baseline} with critic={x.name}: algorithm.baseline=critic "
                "and critic.name (mlp | kernel) go together (an experiment that picks another "
                "baseline, e.g. portfolio_paper's reference, needs algorithm.baseline=critic "
                "with a critic)"
            )
        if step.assesses and cfg.env.batch_size < 2:
            raise ValueError(
                f"env.batch_size={cfg.env.batch_size} with algorithm.reject_worse="
                f"{a.reject_worse}, algorithm.step={step.name}: judging a step compares the "
                "returns of >= 2 episodes per batch; set env.batch_size >= 2, or "
                "algorithm.reject_worse=false and a step that does not adapt"
            )

    def modules(self) -> dict[str, nn.Module]:
        critic: dict[str, nn.Module] = {} if self.critic is None else {"critic": self.critic}
        return {**critic, **super().modules()}

    def kernels_like_policy(self) -> list[Kernel]:
        kernels = []
        if isinstance(self.critic, KernelRidgeCritic) and self.cfg.critic.lengthscale is None:
            kernels.append(self.critic.function.kernel)
        return [*kernels, *super().kernels_like_policy()]

    # ------------------------------------------------------------------ state
    def named_optimizers(self) -> dict[str, Any]:
        """Every optimizer of the learner (and the policy snapshot, and the exploration bonus's
        visit counts), by checkpoint name."""
        bonus = {} if self.bonus is None else {"exploration": self.bonus}
        return {**self.optimizers, "functional": self.optimizer, "snapshot": self.snapshot,
                **bonus}  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        critic = None if self.critic is None else self.critic.state_dict()
        return {
            "critic": None if critic is None else {k: v.detach().cpu() for k, v in critic.items()},
            "optimizers": {k: o.state_dict() for k, o in self.named_optimizers().items()},
            "generator": self.generator.get_state(),
            "replay": [b.cpu() for b in chronological(self.replay)],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if self.critic is not None and state.get("critic") is not None:
            self.critic.load_state_dict(state["critic"])
        saved = state["optimizers"]
        for name, opt in self.named_optimizers().items():
            if name in ("snapshot", "exploration") and name not in saved:
                continue  # files written before step rejection existed, or a bonus added
            if isinstance(opt, torch.optim.Optimizer):
                load_optimizer(opt, saved[name])
            else:
                opt.load_state_dict(saved[name])
        if state.get("generator") is not None:
            self.generator.set_state(state["generator"])
        for old in state.get("replay", []):
            self.replay.extend([old.to(self.cfg.device)])

    # ----------------------------------------------------------------- update
    def fit_critic(self, critic: Critic, batch: TensorDictBase) -> tuple[dict, Design | None]:
        """Fitted TD(lambda) / MC: ``critic.sweeps`` rounds of (value targets with the current
        critic, regression on them), on ``batch`` and the last ``critic.stored_batches`` stored
        ones (§5: the value function refitted on this and the stored batches; their targets
        follow the old policies' actions, a bias traded for the variance of one batch). Each
        round draws its own basis (``critic.basis=fresh``), or all rounds refit one design: a
        random draw (``shared``) or the policy's basis (``policy``: the iteration's design,
        returned for the direction to reuse; else None)."""
        c = self.cfg.critic
        stored = chronological(self.replay)
        batches = [*stored[max(0, len(stored) - c.stored_batches) :], batch]
        mse, refit, design, iterations = float("nan"), None, None, 0
        kernel = isinstance(critic, KernelRidgeCritic)
        for _ in range(c.sweeps):
            pairs = [self.loss.value_targets(b) for b in batches]
            obs, target = (torch.cat(x) for x in zip(*pairs, strict=True))
            if refit is None or c.basis == "fresh":
                if c.basis == "policy" and c.name == "kernel":
                    policy = policy_of(self.actor)
                    design = self.optimizer.design(
                        policy.features(obs.to(policy.function.centres.dtype))
                    )
                # a fresh basis is fitted once: its design is streamed, not held
                refit = critic.fitter(obs, self.generator, design, hold=c.basis != "fresh")
            mse = refit(target)
            if kernel:
                iterations += critic.last_solve["iterations"]
        out = {"train/loss_critic": mse}
        if kernel:  # the sweeps' CG iterations (0: direct)
            out["train/critic_iterations"] = iterations
        return out, design

    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        a = self.cfg.algorithm
        batch.set(
            ("collector", "mask"),
            episodes_mask(batch["next", "done"], a.episodes, self.critic is not None),
        )
        batch.set(
            ("collector", "iteration"), torch.full(batch.shape, iteration, device=batch.device)
        )
        # the last step is judged first: a rejected policy's batch fits no critic
        first = first_episode_mask(batch["next", "done"])  # one episode per row: the start law's
        returns = torch.where(first, batch["next", "reward"].reshape(first.shape), 0).sum(1)
        verdict = self.optimizer.assess(returns)
        metrics = {f"train/{k}": v for k, v in verdict.items()}
        mask = batch["collector", "mask"]
        reward = torch.where(mask, batch["next", "reward"].reshape(mask.shape), 0)
        episodes = max(1, int((batch["next", "done"].reshape(mask.shape) & mask).sum()))
        metrics.update(
            {"train/return_mean": float(reward.sum() / episodes), "train/episodes": episodes,
             "train/used_steps": int(mask.sum())}
        )  # fmt: skip
        if self.bonus is not None:  # after the judging, which reads the env's reward
            metrics.update(self.add_bonus(batch, batch["collector", "mask"].reshape(-1)))
        if verdict.get("rejected"):  # the last step made things worse: undo it, draw again
            self.snapshot.restore(self.actor)
            return {**metrics, "train/eta": 0.0}
        watch, design = Stopwatch(self.cfg.device), None
        if self.critic is not None:
            with watch("critic"):
                fitted, design = self.fit_critic(self.critic, batch)
                metrics.update(fitted)
        if self.optimizer.step_rule.reject_worse:
            self.snapshot.save(self.actor)  # the policy this step starts from
        stored = chronological(self.replay)
        batches = [*stored[max(0, len(stored) - a.reuse_batches) :], batch]
        for b in batches:
            self.loss.value_estimator(b)  # advantages from the fitted critic, for every epoch
        anchor, epochs = None, 0
        while epochs < a.epochs:
            with watch("gradient"):
                outs = [self.loss(b) for b in batches]
                gradient = FunctionalGradient.average([o["gradient"] for o in outs])
            if a.epochs > 1 and anchor is None:  # the epochs share one design and one anchor
                anchor = (gradient.field("outputs").double(), float(a.max_total_kl))
                if design is None and not self.optimizer.basis.own_centres:
                    dtype = policy_of(self.actor).function.centres.dtype
                    design = self.optimizer.design(gradient.centres.to(dtype))
            # raises, f unchanged, on a non-finite update
            step = self.optimizer.step(gradient, design, anchor if epochs > 0 else None)
            if epochs > 0 and step["eta"] == 0.0:
                break  # at the total radius, or no longer improving the surrogate
            stats, epochs = step, epochs + 1
            if "policy" in self.optimizers:
                with watch("parametric"):
                    self.optimizers["policy"].zero_grad()
                    (sum(o["loss_objective"] for o in outs) / len(outs)).backward()
                    self.optimizers["policy"].step()
        self.replay.extend([batch])  # only batches whose update went through are stored
        self.last_gradient = outs[-1]["gradient"]
        return {
            **metrics,
            **watch.metrics(),
            **self.optimizer.timings.metrics(),
            **{f"train/{k}": v for k, v in stats.items()},
            "train/epochs": epochs,
            "train/entropy": float(outs[-1]["entropy"]),
            "train/ess": float(outs[-1]["ess"]),
        }
