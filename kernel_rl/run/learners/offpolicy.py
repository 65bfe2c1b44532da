"""The off-policy functional actor-critics: a kernel actor learning from a replay store.

Every collected transition goes into a ``ReplayStore`` (``kernel_rl.run.replay``: TorchRL's
``ReplayBuffer`` in memory, or in memmap files under the run directory with ``algorithm.memmap``,
verified on resume); from
``learning_starts`` on, each env step buys ``utd`` gradient steps on ``batch_size`` transitions
drawn from it. The critic side is one of TorchRL's own losses, not rewritten (``SACLoss`` /
``DiscreteSACLoss`` for ``algorithm=sac``, ``TD3Loss`` for ``algorithm=td3``: twin MLP
Q-networks with target copies moved by ``KernelSoftUpdate``). The actor is the kernel policy's
f: the loss's actor objective L depends on f only through its values f(s_i) at the batch's
states, so its functional gradient is sum_i dL/df(s_i) k(s_i, .), which a ``FunctionCapture``
around the loss records (``kernel_rl.gradient``). f lives on a basis of ``basis_size``
landmarks, drawn from the replay states by k-means++ seeding and redrawn every
``refresh_every`` env steps (f projected onto the new ones by least squares in H); each actor
step moves f's coefficients on them:

- ``actor_update=adam``: Adam on the coefficients, whose gradient is the functional gradient's
  Euclidean coordinates dL/da_b = sum_i dL/df(s_i) k(s_i, c_b) (a per-coefficient preconditioner);
- ``actor_update=functional``: the ``FunctionalOptimizer``'s step (``algorithm.direction``,
  ``algorithm.step``: by default the gradient projected in H onto the landmarks, its length capped
  by the KL of the Gaussian mean in closed form), the basis Gram factored once per refresh.

Any parametric part of the policy (at ``policy.parametric_lr``) and SAC's log-std (at
``algorithm.lr``) are ordinary parameters with their own Adam.
A checkpoint holds the replay buffer, the critics, their targets, the loss's other state, the
landmarks (f's centres) and every optimizer, so a resumed run ends bit-identical to an
uninterrupted one. ``OffPolicyLearner`` is the shared part; a subclass builds its loss
(``make_loss``) and takes its gradient step (``gradient_step``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import LossModule

from kernel_rl.envs import EnvShape
from kernel_rl.gradient import FunctionalGradient, FunctionCapture
from kernel_rl.objectives.targets import KernelSoftUpdate
from kernel_rl.optim.bases import kmeans_plus_plus
from kernel_rl.policy import policy_of
from kernel_rl.rkhs.compression import project
from kernel_rl.rkhs.design import Design
from kernel_rl.run.checkpoint import NonFiniteState
from kernel_rl.run.learners.base import FunctionalConfig, FunctionalLearner, load_optimizer
from kernel_rl.run.nodes import choices, nonfinite
from kernel_rl.run.replay import ReplayStore

__all__ = ["LANDMARK_POOL", "TRANSITION", "OffPolicyConfig", "OffPolicyLearner"]

#: the transition keys the replay buffer stores
TRANSITION = (
    "observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
    ("next", "terminated"),
)  # fmt: skip
#: replay states k-means++ draws the landmarks from (a uniform sample of the buffer)
LANDMARK_POOL = 20_000


def _vanilla() -> dict[str, Any]:
    return {"_target_": "kernel_rl.optim.VanillaDirection", "eps": 1e-6}


def _kl() -> dict[str, Any]:
    return {"_target_": "kernel_rl.optim.KLStep", "max_kl": 0.01, "line_search_steps": 0}


def actor_groups(actor: ProbabilisticActor, lr: float, parametric_lr: float) -> list[dict]:
    """The actor's trained parameters besides f as Adam's groups: a parametric part (the
    linear or MLP part beside f) at ``parametric_lr`` (``policy.parametric_lr``), the rest (the
    Gaussian head's log-std) at ``lr`` (``algorithm.lr``); empty groups left out."""
    part = policy_of(actor).parametric
    own = [] if part is None else [p for p in part.parameters() if p.requires_grad]
    rest = [p for p in actor.parameters() if p.requires_grad and all(p is not q for q in own)]
    groups = [{"params": rest, "lr": lr}, {"params": own, "lr": parametric_lr}]
    return [g for g in groups if g["params"]]


@dataclass
class OffPolicyConfig(FunctionalConfig):
    """The keys every off-policy learner has: ``buffer_size`` transitions kept (``memmap``: on
    disk under the run directory); ``learning_starts`` env steps before the first gradient
    step; ``batch_size`` transitions per step; ``utd`` gradient steps per env step; ``tau`` the
    target networks' soft-update rate; ``lr`` the critics' (and the policy's parameters') Adam
    rate; ``hidden`` the Q-networks' widths; ``actor_update`` (adam | functional) and
    ``actor_lr`` the kernel actor's step; ``refresh_every`` env steps between landmark draws
    (``basis_size`` landmarks); ``env_copies`` the env copies (``env.batch_size``) of an env
    group that leaves them to the learner (one, as SB3's SAC)."""

    iterations: int = 100
    gamma: float = 0.99
    direction: Any = field(default_factory=_vanilla)
    step: Any = field(default_factory=_kl)
    basis: str = "landmarks"
    basis_size: int = 256
    buffer_size: int = 1_000_000
    memmap: bool = False
    learning_starts: int = 100
    batch_size: int = 256
    utd: float = 1.0
    tau: float = 0.005
    lr: float = 3e-4
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    actor_update: str = "adam"
    actor_lr: float = 3e-3
    refresh_every: int = 5000
    env_copies: int = 1


class OffPolicyLearner(FunctionalLearner):
    """A kernel actor on a landmark basis trained from a replay buffer by a TorchRL actor-critic
    loss (see the module docstring). A subclass sets ``name`` and ``Config``, builds its loss
    (``make_loss``), may add optimizers (``extra_optimizers``), and takes one gradient step
    (``gradient_step``, with ``backpropagate`` and ``follow`` to hand)."""

    Config = OffPolicyConfig
    uses = ()  # its critics are its own (algorithm.hidden); no compression: f stays on landmarks
    ranges = {
        **FunctionalLearner.ranges,
        "buffer_size": (0, 1e9, False, True),
        "learning_starts": (0, 1e9, True, True),
        "batch_size": (0, 1e6, False, True),
        "utd": (0, 1000, False, True),
        "tau": (0, 1, False, True),
        "lr": (0, 1, False, True),
        "actor_lr": (0, 1e3, False, True),
        "refresh_every": (0, 1e9, False, True),
        "env_copies": (1, 1e6, True, True),
    }
    normalize = "auto"  # lengthscales in units of the visited spread where no box is declared
    provides = frozenset({"outputs", "f_values", "scale"})

    def __init__(self, cfg: DictConfig, actor: ProbabilisticActor, env: EnvBase, run_dir: Path):
        super().__init__(cfg, actor, env, run_dir)
        a = cfg.algorithm
        self.function = policy_of(actor).function
        spec = env.action_spec[(0,) * env.batch_dims] if env.batch_dims else env.action_spec
        d = int(env.observation_spec["observation"].shape[-1])
        self.loss: LossModule = self.make_loss(actor, spec, d)
        self.loss.make_value_estimator(gamma=a.gamma)
        self.target = KernelSoftUpdate(self.loss, tau=a.tau)
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            "critic": torch.optim.Adam(self.loss.qvalue_network_params.parameters(), lr=a.lr),
            **self.extra_optimizers(),
        }
        if groups := actor_groups(actor, a.lr, cfg.policy.parametric_lr):
            self.optimizers["actor"] = torch.optim.Adam(groups)
        #: Adam on f's coefficients over the current landmarks (``actor_update=adam``)
        self.coefficients: nn.Parameter | None = None
        self.coefficient_optimizer: torch.optim.Optimizer | None = None
        self.buffer = ReplayStore(
            int(a.buffer_size), int(a.batch_size), cfg.device, run_dir, memmap=bool(a.memmap)
        )
        self.env_steps, self.updates, self.refreshed_at, self.carry = 0, 0, -1, 0.0

    def make_loss(self, actor: ProbabilisticActor, spec: TensorSpec, d: int) -> LossModule:
        """The TorchRL loss of ``actor`` (action spec ``spec``, d-dimensional observations)."""
        raise NotImplementedError

    def extra_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The loss's optimizers besides the critics' (SAC: the temperature's), by name."""
        return {}

    def qvalue(self, inputs: int, outputs: int, **keys: Any) -> ValueOperator:
        """A Q-network of ``algorithm.hidden`` ReLU layers on the run's device: by default
        Q(s, a) from ``observation`` and ``action`` (``inputs`` = d + the action dimension, one
        output); ``keys`` (``in_keys``, ``out_keys``) as ``ValueOperator``'s otherwise."""
        mlp = MLP(
            in_features=inputs, out_features=outputs, num_cells=list(self.cfg.algorithm.hidden),
            activation_class=nn.ReLU,
        )  # fmt: skip
        keys.setdefault("in_keys", ["observation", "action"])
        return ValueOperator(mlp, **keys).to(self.cfg.device)

    @classmethod
    def check(cls, cfg: DictConfig, shape: EnvShape) -> None:
        super().check(cfg, shape)
        a = cfg.algorithm
        choices("algorithm.actor_update", a.actor_update, ("adam", "functional"))
        choices("algorithm.basis", a.basis, ("landmarks",))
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

    @classmethod
    def _check_sizes(cls, cfg: DictConfig, d: int, basis: Any) -> None:
        """f holds its landmarks only: ``policy.capacity`` must hold ``basis_size`` of them."""
        if cfg.policy.capacity < cfg.algorithm.basis_size:
            raise ValueError(
                f"policy.capacity={cfg.policy.capacity} is below algorithm.basis_size="
                f"{cfg.algorithm.basis_size}: f holds one kernel per landmark"
            )

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        adam = None
        if self.coefficient_optimizer is not None:
            assert self.coefficients is not None
            adam = {"value": self.coefficients.detach().clone(),
                    "optimizer": self.coefficient_optimizer.state_dict()}  # fmt: skip
        return {
            **super().state_dict(),
            "loss": self._loss_state(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "coefficients": adam,
            "target": self.target.state_dict(),
            "buffer": self.buffer.state_dict(),
            "counters": {
                "env_steps": self.env_steps,
                "updates": self.updates,
                "refreshed_at": self.refreshed_at,
                "carry": self.carry,
            },  # fmt: skip
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self.loss.load_state_dict(state["loss"], strict=False)  # the actor's is the policy's
        for name, opt in self.optimizers.items():
            load_optimizer(opt, state["optimizers"][name])
        self.target.load_state_dict(state["target"])
        self.buffer.load_state_dict(state["buffer"], self.checkpoint_dir)
        counters = state["counters"]
        self.env_steps, self.updates = int(counters["env_steps"]), int(counters["updates"])
        self.refreshed_at, self.carry = int(counters["refreshed_at"]), float(counters["carry"])
        if state["coefficients"] is not None:
            self._new_coefficient_optimizer()
            assert self.coefficients is not None and self.coefficient_optimizer is not None
            with torch.no_grad():
                self.coefficients.copy_(state["coefficients"]["value"])
            load_optimizer(self.coefficient_optimizer, state["coefficients"]["optimizer"])

    def _loss_state(self) -> dict[str, torch.Tensor]:
        """The loss's own state: the critics, their targets and the temperature (the actor's
        parameters are the policy's, saved with it; loaded into the loss they would stop
        sharing its storage)."""
        return {
            k: v.detach().clone()
            for k, v in self.loss.state_dict().items()
            if not k.startswith("actor_network_params")
        }

    # ---------------------------------------------------------------- landmarks
    def _new_coefficient_optimizer(self) -> None:
        """Adam on f's live coefficients (a fresh state: the landmarks changed)."""
        if self.cfg.algorithm.actor_update != "adam":
            return
        self.coefficients = nn.Parameter(self.function.active_coefficients.detach().clone())
        self.coefficient_optimizer = torch.optim.Adam(
            [self.coefficients], lr=self.cfg.algorithm.actor_lr
        )

    @torch.no_grad()
    def refresh(self) -> dict[str, float]:
        """Draw ``basis_size`` landmarks from the replay states (k-means++ seeding on a uniform
        sample of at most ``LANDMARK_POOL``), project f onto them (least squares in H) and
        restart the coefficients' optimiser; returns the projection's relative residual in H."""
        policy = policy_of(self.actor)
        n = len(self.buffer)
        generator = self.optimizer.generator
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
        self._new_coefficient_optimizer()
        self.target.copy_buffers_()  # a target actor's normaliser as the actor's (fitted by now)
        return {"train/landmarks": float(landmarks.shape[0]), "train/refresh_residual": residual}

    # ----------------------------------------------------------------- update
    def update(self, batch: TensorDictBase, iteration: int) -> dict[str, Any]:
        a = self.cfg.algorithm
        flat = batch.reshape(-1)
        # in the networks' float32 (a MuJoCo env observes in float64)
        rows = flat.select(*TRANSITION).apply(lambda x: x.float() if x.is_floating_point() else x)
        assert rows is not None
        self.buffer.extend(rows.to(self.cfg.device))
        self.env_steps += flat.numel()
        done = batch["next", "done"].reshape(batch.shape)
        reward = batch["next", "reward"].reshape(batch.shape)
        ended = done.flip(1).long().cumsum(1).flip(1) > 0  # steps of episodes that ended here
        episodes = int(done.sum())
        metrics: dict[str, Any] = {
            "train/return_mean": float(torch.where(ended, reward, 0).sum() / max(1, episodes)),
            "train/episodes": episodes,
            "train/buffer": len(self.buffer),
        }
        if self.env_steps < max(a.learning_starts, a.batch_size):
            return metrics
        if self.refreshed_at < 0 or self.env_steps - self.refreshed_at >= a.refresh_every:
            metrics.update(self.refresh())
        steps = self.carry + a.utd * min(flat.numel(), self.env_steps - a.learning_starts)
        n, self.carry = int(steps), steps - int(steps)
        sums: dict[str, list[float]] = {}
        for _ in range(n):
            for key, value in self.gradient_step().items():
                sums.setdefault(key, []).append(value)
            self.updates += 1
        metrics.update({f"train/{k}": sum(v) / len(v) for k, v in sums.items()})
        metrics["train/updates"] = self.updates
        self.check_optimizers()
        return metrics

    def check_optimizers(self) -> None:
        """``NonFiniteState`` naming the parameter group whose optimizer state is not finite (a
        temperature driven by a huge target entropy, a diverged critic): the run stops with its
        last checkpoint kept, which a resume could not load with it."""
        optimizers = {**self.optimizers, "coefficients": self.coefficient_optimizer}
        for name, opt in optimizers.items():
            if opt is not None and (found := nonfinite(opt.state_dict()["state"])) is not None:
                raise NonFiniteState(
                    f"algorithm={self.cfg.algorithm.name}: the optimizer state of the '{name}' "
                    f"parameters ({found[0]}) is not finite after {self.updates} gradient steps"
                )

    def gradient_step(self) -> dict[str, float]:
        """One gradient step on a batch drawn from the buffer; returns its figures (each
        averaged over the steps of an update that report it)."""
        raise NotImplementedError

    def backpropagate(
        self, losses: Callable[[], Mapping[str, torch.Tensor]], keys: tuple[str, ...]
    ) -> tuple[Mapping[str, torch.Tensor], FunctionCapture]:
        """Zero every optimizer's gradients, backpropagate the sum of ``losses()``'s ``keys``
        (in that order) inside a ``FunctionCapture`` of f and step every optimizer (a parameter
        the losses do not reach has no gradient and stays); returns ``losses()``'s output and
        the capture (whose ``gradient()`` is the actor objective's functional gradient when
        the losses evaluated the actor with grad)."""
        for opt in self.optimizers.values():
            opt.zero_grad()
        with FunctionCapture(self.function) as capture:
            out = losses()
            total = out[keys[0]]
            for key in keys[1:]:
                total = total + out[key]
            total.backward()
        for opt in self.optimizers.values():
            opt.step()
        return out, capture

    def follow(self, capture: FunctionCapture) -> dict[str, float]:
        """The actor's half of a step that evaluated the actor objective: f along the captured
        functional gradient (kept for the run's gradient plot), then the targets' soft update;
        returns the actor step's figures."""
        gradient = capture.gradient()
        self.last_gradient = gradient
        stats = self.actor_step(gradient)
        self.target.step()
        return stats

    def actor_step(self, gradient: FunctionalGradient) -> dict[str, float]:
        """Move f's coefficients on the landmarks along ``gradient`` (of -L)."""
        f = self.function
        if self.coefficient_optimizer is None:  # the functional step, on the landmarks
            design = Design(f.kernel, gradient.centres.to(f.centres.dtype), f.active_centres)
            stats = self.optimizer.step(gradient, design)
            return {"eta": stats["eta"], "kl": stats.get("kl", math.nan)}
        assert self.coefficients is not None
        phi = f.kernel.gram(gradient.centres.to(f.centres.dtype), f.active_centres)  # [N, B]
        self.coefficient_optimizer.zero_grad()
        self.coefficients.grad = -(phi.T @ gradient.coefficients.to(phi.dtype)).to(
            self.coefficients.dtype
        )  # dL/da = -Phi^T g
        self.coefficient_optimizer.step()
        with torch.no_grad():
            f.coefficients[: f.num_kernels] = self.coefficients.to(f.coefficients.dtype)
        return {}
