"""The off-policy functional learners: a kernel f learning from a replay store.

Every collected transition goes into a ``ReplayStore`` (``kernel_rl.run.replay``: TorchRL's
``ReplayBuffer`` in memory, or in memmap files under the run directory with ``algorithm.memmap``,
verified on resume); from ``learning_starts`` on, each env step buys ``utd`` gradient steps on
``batch_size`` transitions drawn from it, each on the learner's ``TDLoss``
(``kernel_rl.objectives.temporal_difference``): an actor-critic's, whose twin MLP critics are
its own (``kernel_rl.run.learners.actor_critic``: ``algorithm=sac``, ``algorithm=td3``, the
maths of TorchRL's ``SACLoss`` / ``DiscreteSACLoss`` / ``TD3Loss`` on stacked critics), or
DQN's, whose Q-function is f itself (``algorithm=dqn``). The loss depends on the kernel
policy's f only through its values f(s_i) at the batch's states, so its functional gradient is
sum_i dL/df(s_i) k(s_i, .), which a ``FunctionCapture`` around the loss records
(``kernel_rl.gradient``). f lives on a basis of ``basis_size``
landmarks, drawn from the replay states by k-means++ seeding and redrawn every
``refresh_every`` env steps (f projected onto the new ones by least squares in H); each actor
step moves f on them by the learner's ``ActorUpdate`` (``algorithm.actor_update``:
``kernel_rl.run.learners.actor_update``; Adam on the coefficients by default, the functional
step, or f held at zero), the one part that reads ``algorithm.direction`` / ``step``.

Every other trained parameter (an actor-critic's critics, SAC's temperature, the Gaussian head's
log-std, at ``algorithm.lr``; any parametric part of the policy at ``policy.parametric_lr``)
steps by one fused Adam, a named parameter group each. One gradient step (``gradient_step``)
reads top to bottom: sample, the losses inside a ``FunctionCapture`` of f, one backward, Adam,
f along the captured functional gradient, the targets' soft update. Its figures stay tensors
until the iteration's end (no host synchronisation per step).
Collection is SB3's with ``train_freq``: each iteration steps every env copy ``train_freq``
times and its episodes run on into the next (as ``algorithm=online``'s; null: ``env.max_steps``
steps with every copy reset at each iteration, as before). What the config leaves to data (the
normaliser's unbounded dimensions, ``kernel.lengthscale=auto``) is fitted from the replay at the
first landmark draw, not from the first batch, which may hold a single step.
``algorithm.total_steps`` gives the budget in env steps (whole collections) in place of
``iterations``. An ``exploration`` bonus (``exploration=density``) is added to each transition's
reward as it is stored, from its next state, fixed from then on as a count-based bonus is.
A checkpoint holds the replay buffer, the critics, their targets, the loss's other state, the
landmarks (f's centres), every optimizer, a bonus's visit counts and the episodes in progress
(exact for a project env, restarted with a warning for a gymnasium one:
``kernel_rl.run.episodes``), so a resumed run ends bit-identical to an uninterrupted one where
its envs can be saved. ``OffPolicyLearner`` is the shared part; a subclass builds its loss
(``make_loss``), names its figures and says which steps move the actor and the targets
(``moves_actor``, ``moves_targets``).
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
from torch import Tensor
from torch.profiler import record_function
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import EnvShape
from kernel_rl.gradient import FunctionCapture
from kernel_rl.objectives.temporal_difference import TDLoss
from kernel_rl.optim.bases import kmeans_plus_plus
from kernel_rl.policy import policy_of
from kernel_rl.rkhs.compression import project
from kernel_rl.run.builders import make_bonus
from kernel_rl.run.checkpoint import NonFiniteState
from kernel_rl.run.checks import choices, nonfinite
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners.actor_update import ACTOR_UPDATES, ActorUpdate
from kernel_rl.run.learners.base import (
    DIRECTION_DOC,
    STEP_DOC,
    Learner,
    LearnerConfig,
    load_optimizer,
    strategy,
)
from kernel_rl.run.replay import ReplayStore

__all__ = ["LANDMARK_POOL", "STATE_FORMAT", "TRANSITION", "OffPolicyConfig", "OffPolicyLearner"]

#: the transition keys the replay buffer stores
TRANSITION = (
    "observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
    ("next", "terminated"),
)  # fmt: skip
#: replay states k-means++ draws the landmarks from (a uniform sample of the buffer)
LANDMARK_POOL = 20_000
#: the learner state's format: 3 since the actor update is a part of its own (a checkpoint of
#: an older format is refused on resume, not half loaded)
STATE_FORMAT = 3
#: what wrote each older format (named when a resume refuses it)
OLD_FORMATS = {
    1: "TorchRL's vmapped losses, before the stacked critics",
    2: "the stacked critics with the actor update inherited from FunctionalLearner",
}


def actor_groups(actor: ProbabilisticActor, lr: float | None, parametric_lr: float) -> list[dict]:
    """The actor's trained parameters besides f as Adam's named groups: ``parametric`` (the
    linear or MLP part beside f) at ``parametric_lr`` (``policy.parametric_lr``), ``actor`` the
    rest (the Gaussian head's log-std) at ``lr`` (``algorithm.lr``); empty groups left out. With
    ``lr`` None the actor may have no such rest (a learner whose actor has no log-std to train
    says so), else ValueError."""
    part = policy_of(actor).parametric
    own = [] if part is None else [p for p in part.parameters() if p.requires_grad]
    rest = [p for p in actor.parameters() if p.requires_grad and all(p is not q for q in own)]
    if rest and lr is None:
        raise ValueError(
            f"the actor has {len(rest)} trained parameter tensors besides f and its parametric "
            "part (a Gaussian head's log-std) that this learner has no learning rate for"
        )
    groups: list[dict[str, Any]] = [
        {"params": rest, "lr": lr, "name": "actor"},
        {"params": own, "lr": parametric_lr, "name": "parametric"},
    ]
    return [g for g in groups if g["params"]]


@dataclass
class OffPolicyConfig(LearnerConfig):
    """The keys every off-policy learner has, each declared with its doc and range on its field
    (``knob``: docs/configuration.md's generated table lists them); ``direction``, ``step`` and
    ``regularization`` are read by ``actor_update=functional`` only."""

    iterations: int = 100
    total_steps: int | None = knob(
        None, "env steps to train, replacing iterations (whole collections of them)",
        (1, 1e12, True, True),
    )  # fmt: skip
    gamma: float = 0.99
    direction: Any = strategy("VanillaDirection", DIRECTION_DOC + " (actor_update=functional)",
                              eps=1e-8)  # fmt: skip
    step: Any = strategy("KLStep", STEP_DOC + " (actor_update=functional)", max_kl=0.01,
                         at_basis=False, line_search_steps=0)  # fmt: skip
    basis: str = knob("landmarks", "landmarks: k-means++ seeding of the replay states")
    basis_size: int = knob(256, "the landmarks f lives on", (0, 1e6, False, True))
    regularization: float = knob(0.0, "lambda of the norm penalty (actor_update=functional)",
                                 (0, math.inf, True, False))  # fmt: skip
    buffer_size: int = knob(1_000_000, "transitions kept", (0, 1e9, False, True))
    memmap: bool = knob(False, "the buffer on disk under the run directory")
    learning_starts: int = knob(100, "env steps before the first gradient step",
                                (0, 1e9, True, True))  # fmt: skip
    batch_size: int = knob(256, "transitions per gradient step", (0, 1e6, False, True))
    utd: float = knob(1.0, "gradient steps per env step", (0, 1000, False, True))
    tau: float = knob(0.005, "the target networks' soft-update rate", (0, 1, False, True))
    actor_update: str = knob("adam", "adam | functional | none: how f moves (ACTOR_UPDATES)")
    actor_lr: float = knob(3e-3, "Adam's rate on f's coefficients", (0, 1e3, False, True))
    refresh_every: int = knob(5000, "env steps between landmark draws", (0, 1e9, False, True))
    env_copies: int = knob(1, "env.batch_size where the env group leaves it to the learner",
                           (1, 1e6, True, True))  # fmt: skip
    train_freq: int | None = knob(
        None,
        "env steps per copy per collection, episodes running on (null: env.max_steps, reset each)",
        (1, 1e9, True, True),
    )


class OffPolicyLearner(Learner):
    """A kernel actor on a landmark basis trained from a replay buffer by a ``TDLoss`` (see the
    module docstring). A subclass sets ``name`` and ``Config``, builds its loss (``make_loss``),
    may add Adam groups (``adam_groups``), names the step's ``figures`` and says which gradient
    steps move the actor and the targets (``moves_actor``, ``moves_targets``)."""

    Config = OffPolicyConfig
    #: no critic or compression group (a critic is the loss's own; f stays on landmarks); an
    #: exploration bonus is added to the rewards the replay stores
    uses = ("exploration",)
    normalize = "auto"  # lengthscales in units of the visited spread where no box is declared
    #: what captures the actor's functional gradients (an actor update's messages name it)
    gradient_producer: str = "FunctionCapture around its loss"
    #: the loss's outputs each gradient step reports (averaged over the steps that have them)
    figures: tuple[str, ...] = ("loss_actor", "loss_qvalue")

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        a = cfg.algorithm
        self.function = policy_of(actor).function
        spec = env.action_spec[(0,) * env.batch_dims] if env.batch_dims else env.action_spec
        d = int(env.observation_spec["observation"].shape[-1])
        self.loss: TDLoss = self.make_loss(actor, spec, d)
        #: one Adam for every parameter but f's coefficients (``adam_groups``: a critic's, the
        #: loss's own, the actor's log-std and parametric part, a named group each); None where
        #: there are none (a kernel Q-function alone)
        groups = self.adam_groups()
        self.adam = torch.optim.Adam(groups, fused=True) if groups else None
        #: the learner's draws (the landmarks), seeded from the run's seed
        self.generator = torch.Generator().manual_seed(cfg.seed)
        #: how f moves along the captured functional gradient (``algorithm.actor_update``)
        self.actor_update: ActorUpdate = ACTOR_UPDATES.get(a.actor_update)(
            cfg, actor, self.generator
        )
        self.buffer = ReplayStore(
            int(a.buffer_size), int(a.batch_size), cfg.device, run_dir, memmap=bool(a.memmap)
        )
        self.env_steps, self.updates, self.refreshed_at, self.fractional_steps = 0, 0, -1, 0.0
        #: each env copy's return so far in its episode in progress (episodes that run on)
        self.running: Tensor | None = None
        self.bonus = make_bonus(cfg, env)  # added to the rewards as they are stored

    def make_loss(self, actor: ProbabilisticActor, spec: TensorSpec, d: int) -> TDLoss:
        """The loss of ``actor`` (action spec ``spec``, d-dimensional observations)."""
        raise NotImplementedError

    def adam_groups(self) -> list[dict[str, Any]]:
        """The named parameter groups of the learner's Adam: here the actor's parametric part
        at ``policy.parametric_lr`` (an actor-critic adds its critics', its loss's and the
        log-std's)."""
        return actor_groups(self.actor, None, self.cfg.policy.parametric_lr)

    @classmethod
    def steps_per_batch(cls, cfg: DictConfig) -> int:
        """``algorithm.train_freq`` steps per env copy, else ``env.max_steps``."""
        a = cfg.algorithm
        return int(a.train_freq) if a.train_freq is not None else int(cfg.env.max_steps)

    @classmethod
    def fill_defaults(cls, cfg: DictConfig) -> None:
        """``algorithm.total_steps``, when set, gives ``iterations``: that many env steps in
        whole collections (``frames_per_batch``); a budget that is not a whole number of them
        is refused, naming the nearest that are."""
        super().fill_defaults(cfg)
        a = cfg.algorithm
        if a.total_steps is None or a.total_steps < 1:  # (a bad value: the range check's)
            return
        per = cls.frames_per_batch(cfg)
        if a.total_steps % per:
            below = a.total_steps // per * per
            nearest = " or ".join(str(n) for n in (below, below + per) if n > 0)
            raise ValueError(
                f"algorithm.total_steps={a.total_steps} is not a whole number of collections of "
                f"{per} env steps (env.batch_size x algorithm.train_freq, or x env.max_steps "
                f"without it): use {nearest}, or set algorithm.train_freq"
            )
        a.iterations = a.total_steps // per

    @classmethod
    def resets_each_batch(cls, cfg: DictConfig) -> bool:
        """Without ``train_freq`` only: with it, episodes run on across collections."""
        return cfg.algorithm.train_freq is None

    def fit(self, observations: Tensor, first: bool) -> None:
        """Nothing from a batch: the first landmark draw fits from the replay (``refresh``)."""

    def moves_actor(self) -> bool:
        """Whether the next gradient step moves the actor: every one here."""
        return True

    def moves_targets(self) -> bool:
        """Whether the next gradient step moves the targets: with the actor, here."""
        return self.moves_actor()

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        a = cfg.algorithm
        choices("algorithm.actor_update", a.actor_update, ACTOR_UPDATES.names())
        ACTOR_UPDATES.get(a.actor_update).check(cfg, shape, cls.gradient_producer)
        choices("algorithm.basis", a.basis, ("landmarks",))
        if cfg.policy.capacity < a.basis_size:
            raise ValueError(
                f"policy.capacity={cfg.policy.capacity} is below algorithm.basis_size="
                f"{a.basis_size}: f holds one kernel per landmark"
            )
        if a.batch_size > a.buffer_size:
            raise ValueError(
                f"algorithm.batch_size={a.batch_size} exceeds algorithm.buffer_size={a.buffer_size}"
            )
        total = a.iterations * cls.frames_per_batch(cfg)
        if a.memmap and a.buffer_size < total:
            raise ValueError(
                f"algorithm.memmap with algorithm.buffer_size={a.buffer_size} below the run's "
                f"{total} env steps: a memmap buffer is resumed from its files as they are, "
                "which is exact only while it never wraps; raise algorithm.buffer_size"
            )

    @classmethod
    def check_budget(cls, cfg: DictConfig) -> None:
        """A run whose env steps never reach ``learning_starts``, or whose ``utd`` gives no
        gradient step, would save an untrained policy: refused naming the keys."""
        a = cfg.algorithm
        frames = cls.frames_per_batch(cfg)
        total = a.iterations * frames
        start = max(a.learning_starts, a.batch_size)
        if total < start:
            raise ValueError(
                f"algorithm.iterations={a.iterations} x {frames} env steps per batch = {total} env "
                f"steps never reach algorithm.learning_starts={a.learning_starts} (and "
                f"algorithm.batch_size={a.batch_size}): the run would take no gradient step; raise "
                "algorithm.iterations or lower algorithm.learning_starts"
            )
        if cls.gradient_steps(cfg) < 1:
            raise ValueError(
                f"algorithm.utd={a.utd} gradient steps per env step over the {total} env steps "
                f"after algorithm.learning_starts={a.learning_starts} is no gradient step; raise "
                "algorithm.utd"
            )

    @classmethod
    def gradient_steps(cls, cfg: DictConfig) -> int:
        """The gradient steps of a whole run (``update``'s count, in closed form): ``utd`` per env
        step from ``learning_starts`` on, counted from the first batch that fills the buffer to
        ``max(learning_starts, batch_size)``."""
        a = cfg.algorithm
        frames = cls.frames_per_batch(cfg)
        first = -(-max(a.learning_starts, a.batch_size) // frames)  # batches until then
        if first > a.iterations:
            return 0
        learned = min(frames, first * frames - a.learning_starts) + (a.iterations - first) * frames
        return int(a.utd * learned)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "generator": self.generator.get_state(),
            "loss": self._loss_state(),
            "adam": None if self.adam is None else self.adam.state_dict(),
            "actor_update": self.actor_update.state_dict(),
            "buffer": self.buffer.state_dict(),
            "counters": {
                "env_steps": self.env_steps,
                "updates": self.updates,
                "refreshed_at": self.refreshed_at,
                "fractional_steps": self.fractional_steps,
            },  # fmt: skip
            "running": None if self.running is None else self.running.clone(),
            "exploration": None if self.bonus is None else self.bonus.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if (found := state.get("format", 1)) != STATE_FORMAT:
            raise ValueError(
                f"algorithm={self.cfg.algorithm.name}: this checkpoint's learner state is of "
                f"format {found} ({OLD_FORMATS.get(found, 'unknown')}), this version's "
                f"{STATE_FORMAT}; resume it with the kernel_rl version that wrote it, or start "
                "the run again"
            )
        mine = self._loss_state()
        if set(state["loss"]) != set(mine):
            raise ValueError(
                f"algorithm={self.cfg.algorithm.name}: the checkpoint's loss state has the keys "
                f"{sorted(state['loss'])}, this run's loss {sorted(mine)}"
            )
        self.generator.set_state(state["generator"])
        self.loss.load_state_dict(state["loss"], strict=False)  # the actor's is the policy's
        if self.adam is not None:
            load_optimizer(self.adam, state["adam"])
        self.buffer.load_state_dict(state["buffer"], self.checkpoint_dir)
        counters = state["counters"]
        self.env_steps, self.updates = int(counters["env_steps"]), int(counters["updates"])
        self.refreshed_at = int(counters["refreshed_at"])
        # (named "carry" in files written before 2026-12-25)
        self.fractional_steps = float(counters.get("fractional_steps", counters.get("carry")))
        self.running = None if state["running"] is None else state["running"].clone()
        self.actor_update.load_state_dict(state["actor_update"])
        if self.bonus is not None and state.get("exploration") is not None:
            self.bonus.load_state_dict(state["exploration"])

    def _loss_state(self) -> dict[str, torch.Tensor]:
        """The loss's own state: the critics, their targets, the temperature, a target actor
        (the actor's own tensors are the policy's, saved with it)."""
        return {
            k: v.detach().clone()
            for k, v in self.loss.state_dict().items()
            if not k.startswith("actor.")
        }

    # ---------------------------------------------------------------- landmarks
    @torch.no_grad()
    def refresh(self) -> dict[str, float]:
        """Draw ``basis_size`` landmarks from the replay states (k-means++ seeding on a uniform
        sample of at most ``LANDMARK_POOL``), project f onto them (least squares in H) and
        restart the actor update; returns the projection's relative residual in H. The first
        draw fits what the config leaves to data from every replay state first (``Learner.fit``:
        f and any parametric part are still zero, so the policy's mean had not depended on it)."""
        policy = policy_of(self.actor)
        n = len(self.buffer)
        if self.refreshed_at < 0:
            whole = torch.arange(n, device=self.cfg.device)
            super().fit(self.buffer.rows(whole)["observation"], first=True)
        generator = self.generator
        pick = torch.randperm(n, generator=generator)[:LANDMARK_POOL].to(self.cfg.device)
        states = self.buffer.rows(pick)["observation"]
        z = policy.features(states.to(self.function.centres.dtype)).double()
        landmarks = kmeans_plus_plus(z.unique(dim=0), self.cfg.algorithm.basis_size, generator)
        f = self.function
        residual = 0.0
        if f.num_kernels:
            projected = project(
                f.kernel, f.active_centres.double(), f.active_coefficients.double(), landmarks
            )
            coefficients, residual = projected.coefficients, projected.relative_residual
        else:
            coefficients = torch.zeros(landmarks.shape[0], f.output_dim, dtype=torch.float64)
        f.assign_(landmarks, coefficients.to(landmarks.device))
        self.refreshed_at = self.env_steps
        self.actor_update.restart()
        self.loss.copy_buffers_()  # a target actor's normaliser as the actor's (fitted by now)
        return {"train/landmarks": float(landmarks.shape[0]), "train/refresh_residual": residual}

    # ----------------------------------------------------------------- update
    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        a = self.cfg.algorithm
        flat = batch.reshape(-1)
        # in the networks' float32 (a MuJoCo env observes in float64)
        rows = flat.select(*TRANSITION).apply(lambda x: x.float() if x.is_floating_point() else x)
        assert rows is not None
        returns = self.episode_returns(batch)  # the env's own rewards
        metrics: dict[str, Any] = {
            "train/return_mean": float(returns.mean()) if returns.numel() else 0.0,
            "train/episodes": returns.numel(),
        }
        if self.bonus is not None:
            metrics.update(self.add_bonus(rows))
        with record_function("step/extend"):
            self.buffer.extend(rows.to(self.cfg.device))
        self.env_steps += flat.numel()
        metrics["train/buffer"] = len(self.buffer)
        if self.env_steps < max(a.learning_starts, a.batch_size):
            return metrics
        if self.refreshed_at < 0 or self.env_steps - self.refreshed_at >= a.refresh_every:
            with record_function("step/refresh"):
                metrics.update(self.refresh())
        steps = self.fractional_steps + a.utd * min(
            flat.numel(), self.env_steps - a.learning_starts
        )
        n, self.fractional_steps = int(steps), steps - int(steps)
        sums: dict[str, Tensor] = {}  # read once, after the steps
        counts: dict[str, int] = {}
        for _ in range(n):
            for key, value in self.gradient_step().items():
                sums[key] = sums[key] + value if key in sums else value
                counts[key] = counts.get(key, 0) + 1
            self.updates += 1
        metrics.update({f"train/{k}": float(v) / counts[k] for k, v in sums.items()})
        metrics["train/updates"] = self.updates
        self.check_optimizers()
        return metrics

    def episode_returns(self, batch: TensorDictBase) -> Tensor:
        """The returns of the episodes that ended in ``batch`` [copies, T] (float64, in the
        order they ended), each from its start, which may lie in an earlier batch when episodes
        run on (``self.running`` carries each copy's return so far)."""
        done = batch["next", "done"].reshape(batch.shape)
        reward = batch["next", "reward"].reshape(batch.shape).double()
        running = torch.zeros_like(reward[:, 0])
        if self.running is not None and not self.resets_each_batch(self.cfg):
            running = self.running.to(reward.device)
        ended = []
        for t in range(batch.shape[1]):
            running = running + reward[:, t]
            ended.append(running[done[:, t]])
            running = torch.where(done[:, t], 0.0, running)
        self.running = running.cpu()
        return torch.cat(ended)

    def check_optimizers(self) -> None:
        """``NonFiniteState`` naming the parameter group whose optimizer state is not finite (a
        temperature driven by a huge target entropy, a diverged critic): the run stops with its
        last checkpoint kept, which a resume could not load with it."""
        adam = self.adam
        groups: list[tuple[str, list, torch.optim.Optimizer]] = (
            [] if adam is None else [(g["name"], g["params"], adam) for g in adam.param_groups]
        )
        for name, params, opt in [*groups, *self.actor_update.optimizers()]:
            for p in params:
                if (found := nonfinite(dict(opt.state.get(p, {})))) is not None:
                    raise NonFiniteState(
                        f"algorithm={self.cfg.algorithm.name}: the optimizer state of the '{name}' "
                        f"parameters ({found[0]}) is not finite after {self.updates} gradient steps"
                    )

    def gradient_step(self) -> dict[str, Tensor]:
        """One gradient step on a batch drawn from the buffer, as TorchRL's sota SAC's
        ``update()``: the losses inside a capture of f, one backward of their sum, Adam; on a
        step that moves the actor (``moves_actor``), f along the captured functional gradient
        (kept for the run's gradient plot) and the targets' soft update. Returns ``figures``
        (tensors: read once per iteration), with the functional step's where it has them."""
        with record_function("step/sample"):
            sample = self.buffer.sample()
        moves = self.moves_actor()
        with record_function("step/losses"), FunctionCapture(self.function) as capture:
            out = self.loss(sample, actor=moves)
        with record_function("step/backward"):
            total = sum(out[k] for k in self.loss.objectives if k in out.keys())
            if self.adam is not None:
                self.adam.zero_grad(set_to_none=True)
            total.backward()
        if self.adam is not None:
            with record_function("step/adam"):
                self.adam.step()
        figures: dict[str, Any] = {k: out[k].detach() for k in self.figures if k in out.keys()}
        if moves:
            with record_function("step/actor"):
                self.last_gradient = gradient = capture.gradient()
                figures.update(self.actor_update.step(gradient))
        if self.moves_targets():
            with record_function("step/targets"):
                self.loss.update_targets(self.cfg.algorithm.tau)
        return figures
