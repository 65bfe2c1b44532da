"""Mountain Car (paper §4.1), a batch of independent cars in torch.

Dynamics are gymnasium's ``MountainCar-v0``, step for step (computed in float64 as gymnasium does):

    v <- clip(v + force * push - gravity * cos(3 x), -0.07, 0.07);  x <- x + v

with force 0.001, gravity 0.0025, x in [-1.2, 0.6], goal x >= 0.5 with v >= 0.

The paper's variant (the defaults): two actions (push back / push forward), start at (-0.5, 0),
reward -1 and the end of the episode for leaving the back of the state space (x < -1.2), +1 for
reaching the top (discounted by the return's gamma^t), 0 otherwise. Gymnasium's variant:
``num_actions=3`` (back / none / forward), ``start="uniform"`` (x ~ U[-0.6, -0.4]),
``back="wall"`` (x clipped at -1.2, v zeroed), ``reward="gym"`` (-1 per step).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import torch
from torchrl.data import Bounded, Categorical, Composite

from kernel_rl.envs.base import BatchedTorchEnv
from kernel_rl.envs.task import Task

__all__ = ["MountainCarEnv", "MountainCarTask", "optimal_steps"]

#: a greedy policy within this factor of the optimum counts as near-optimal (the paper's claim)
NEAR_OPTIMAL = 1.05

FORCE, GRAVITY, MAX_SPEED = 0.001, 0.0025, 0.07
MIN_POSITION, MAX_POSITION, GOAL_POSITION = -1.2, 0.6, 0.5
PAPER_START = (-0.5, 0.0)
#: the largest shaping coefficient: beyond it the shaping term drowns the task's reward (+-1)
#: by more than six orders of magnitude and its sums overflow float32 returns
MAX_SHAPING = 1e6


def _push(action: torch.Tensor, num_actions: int) -> torch.Tensor:
    """Action index -> push in {-1, 0, +1}."""
    a = action.to(torch.float64)
    return a - 1.0 if num_actions == 3 else 2.0 * a - 1.0


def energy(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The car's mechanical energy in the discrete dynamics' units, scaled to 0 at the valley's
    bottom at rest and 1 at the goal at rest: potential GRAVITY sin(3x) / 3 plus v^2 / 2."""
    e = GRAVITY * torch.sin(3 * x) / 3 + v * v / 2
    low, high = -GRAVITY / 3, GRAVITY * math.sin(3 * GOAL_POSITION) / 3
    return (e - low) / (high - low)


def _dynamics(x, v, push, back: str):
    """One step of gymnasium's dynamics. Returns (x, v, out_of_back)."""
    v = (v + push * FORCE + torch.cos(3 * x) * (-GRAVITY)).clamp(-MAX_SPEED, MAX_SPEED)
    x = x + v
    out_back = x < MIN_POSITION
    x = x.clamp(MIN_POSITION, MAX_POSITION)
    if back == "wall":
        v = torch.where((x == MIN_POSITION) & (v < 0), torch.zeros_like(v), v)
    return x, v, out_back if back == "penalty" else torch.zeros_like(out_back)


class MountainCarEnv(BatchedTorchEnv):
    """A batch of Mountain Cars.

    Args:
        batch_size: number of cars.
        num_actions: 2 (the paper: back / forward) or 3 (gymnasium: back / none / forward).
        start: ``"fixed"`` at ``start_state`` (the paper), ``"uniform"`` (gymnasium's
            x ~ U[-0.6, -0.4], v = 0), ``"state_space"`` (exploring starts: x ~ U[-1.2, 0.5),
            v ~ U[-0.07, 0.07]) or ``"mixed"`` (the first half of the batch at ``start_state``,
            the rest exploring).
        start_state: (x, v) of the fixed start.
        back: ``"penalty"`` (leaving x < -1.2 ends the episode) or ``"wall"`` (gymnasium).
        reward: ``"paper"`` (+1 at the goal, -1 out of the back) or ``"gym"`` (-1 per step).
        shaping: c >= 0 of a potential-based shaping term (Ng, Harada & Russell 1999) added to
            the reward, c (gamma Phi(s') - Phi(s)) with Phi = ``energy`` and Phi = 0 after a
            termination: it leaves the optimal policies of the discounted problem unchanged
            (for ``shaping_gamma`` = the learner's gamma) and pays for pumping energy. 0: none.
        shaping_gamma: the gamma of the shaping term (the configs set it to ``algorithm.gamma``
            unless ``env.options.shaping_gamma`` is given).
        max_steps: horizon; the episode is truncated after it.
        device, seed: see ``BatchedTorchEnv``.

    Observation ``"observation"`` [B, 2] = (position, velocity), float32. Action ``"action"`` [B]:
    an integer index (``Categorical``).
    """

    state_names = ("x", "v")

    env_name = "mountain_car"
    training_only = ("shaping", "shaping_gamma")

    def __init__(
        self,
        batch_size: int = 1,
        num_actions: Literal[2, 3] = 2,
        start: Literal["fixed", "uniform", "state_space", "mixed"] = "fixed",
        start_state: tuple[float, float] = PAPER_START,
        back: Literal["penalty", "wall"] = "penalty",
        reward: Literal["paper", "gym"] = "paper",
        max_steps: int = 400,
        shaping: float = 0.0,
        shaping_gamma: float = 1.0,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ):
        if not (0 <= shaping <= MAX_SHAPING and 0 <= shaping_gamma <= 1):
            raise ValueError(
                f"shaping must be in [0, {MAX_SHAPING:g}] and shaping_gamma in [0, 1], got "
                f"{shaping}, {shaping_gamma}"
            )
        self.shaping, self.shaping_gamma = float(shaping), float(shaping_gamma)
        for name, value, allowed in (
            ("num_actions", num_actions, (2, 3)),
            ("start", start, ("fixed", "uniform", "state_space", "mixed")),
            ("back", back, ("penalty", "wall")),
            ("reward", reward, ("paper", "gym")),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        x0, v0 = start_state
        if not (MIN_POSITION <= x0 <= MAX_POSITION and -MAX_SPEED <= v0 <= MAX_SPEED):
            raise ValueError(f"start_state {start_state} is outside the state space")
        self.num_actions, self.start, self.start_state = int(num_actions), start, (x0, v0)
        self.back, self.reward_kind = back, reward
        super().__init__(batch_size, max_steps, device, seed)
        self.x = torch.zeros(self.batch_size, dtype=torch.float64, device=self.device)
        self.v = torch.zeros_like(self.x)

    def _make_specs(self) -> None:
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(
                low=torch.tensor([MIN_POSITION, -MAX_SPEED]).expand(*bs, 2),
                high=torch.tensor([MAX_POSITION, MAX_SPEED]).expand(*bs, 2),
                shape=(*bs, 2),
                dtype=torch.float32,
                device=self.device,
            ),
            shape=bs,
        )
        self.action_spec = Categorical(self.num_actions, shape=bs, device=self.device)

    def _init_state(self, mask: torch.Tensor) -> None:
        if self.start == "fixed":
            x0 = torch.full_like(self.x, self.start_state[0])
            v0 = torch.full_like(self.v, self.start_state[1])
        else:
            u = torch.rand(
                2, *self.batch_size, generator=self.rng, device=self.device, dtype=torch.float64
            )
            if self.start == "uniform":
                x0, v0 = -0.6 + 0.2 * u[0], torch.zeros_like(self.v)
            else:
                x0 = MIN_POSITION + (GOAL_POSITION - MIN_POSITION) * u[0]
                v0 = MAX_SPEED * (2 * u[1] - 1)
            if self.start == "mixed":
                half = self.batch_size[0] // 2
                x0[:half], v0[:half] = self.start_state
        self.x = torch.where(mask, x0, self.x)
        self.v = torch.where(mask, v0, self.v)

    def _transition(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        push = _push(action.reshape(self.batch_size), self.num_actions)
        before = energy(self.x, self.v) if self.shaping else None
        self.x, self.v, out_back = _dynamics(self.x, self.v, push, self.back)
        at_goal = (self.x >= GOAL_POSITION) & (self.v >= 0)
        if self.reward_kind == "paper":
            reward = at_goal.double() - out_back.double()
        else:
            reward = -torch.ones_like(self.x)
        done = at_goal | out_back
        if before is not None:
            after = torch.where(done, 0.0, energy(self.x, self.v))
            reward = reward + self.shaping * (self.shaping_gamma * after - before)
        return reward, done

    def _observe(self):
        return self._td(observation=torch.stack([self.x, self.v], -1).to(torch.float32))

    def task(self) -> MountainCarTask:
        """Goal rate and steps to the goal; from a fixed start, the optimum (within 200 steps)."""
        optimum = None
        if self.start == "fixed":
            optimum = optimal_steps(self.start_state, self.num_actions, self.back, horizon=200)
        return MountainCarTask(
            deterministic=self.start == "fixed",
            reference={} if optimum is None else {"optimal_steps": optimum},
            plot_names=("position x", "velocity v"),
            near_optimal_key="steps_to_goal" if optimum is not None else None,
            near_optimal_limit=None if optimum is None else NEAR_OPTIMAL * optimum,
            success_key="goal_rate",
        )

    def set_state(self, x: torch.Tensor, v: torch.Tensor) -> None:
        """Put every car at (x [B], v [B]) (for plots and tests); does not reset the step count."""
        self.x = (
            torch.as_tensor(x, dtype=torch.float64, device=self.device)
            .expand(self.batch_size)
            .clone()
        )
        self.v = (
            torch.as_tensor(v, dtype=torch.float64, device=self.device)
            .expand(self.batch_size)
            .clone()
        )


class MountainCarTask(Task):
    """An episode reaches the goal when it terminates at x >= 0.5 (whatever the reward)."""

    def metrics(self, rollout, mask, seed):
        x = rollout["next", "observation"][..., 0].reshape(mask.shape)
        term = rollout["next", "terminated"].reshape(mask.shape)
        reached = (mask & term & (x >= GOAL_POSITION)).any(1)
        lengths = mask.sum(1).double()
        return {
            "goal_rate": float(reached.double().mean()),
            "steps_to_goal": float(lengths[reached].mean()) if reached.any() else None,
        }

    def summary(self, metrics):
        """The final greedy steps to the goal, beside the reference optimum (fixed start)."""
        if self.near_optimal_key is None:
            return {}
        return {"eval_steps_to_goal": metrics.get("steps_to_goal")}


@lru_cache(maxsize=32)
@torch.no_grad()
def optimal_steps(
    start_state: tuple[float, float] = PAPER_START,
    num_actions: int = 2,
    back: Literal["penalty", "wall"] = "penalty",
    max_switches: int = 3,
    horizon: int = 200,
) -> int | None:
    """The minimal number of steps from ``start_state`` to the goal on the deterministic dynamics.

    Exhaustive search over every bang-bang action sequence (full push back or forward, which is
    what a minimum-time control of this system uses; the 3-action "none" never shortens a path)
    with at most ``max_switches`` switches within ``horizon`` steps, all simulated at once in
    float64. Returns None if no such sequence reaches the goal.
    """
    if num_actions not in (2, 3):
        raise ValueError(f"num_actions must be 2 or 3, got {num_actions}")
    best = None
    for k in range(max_switches + 1):
        # to beat ``best`` the goal must come by step best - 1, so the actions of steps 0 ..
        # best - 2 are all that matter: later switches need not be searched (exact; from (-0.5, 0),
        # C(100, 3) instead of C(199, 3) 3-switch sequences, 8x fewer)
        last = horizon if best is None else best - 1
        times = (
            torch.combinations(torch.arange(1, last), r=k)
            if k
            else torch.empty(1, 0, dtype=torch.long)
        )
        if len(times) == 0:
            continue
        times = times.repeat(2, 1)
        first = torch.cat([torch.zeros(len(times) // 2), torch.ones(len(times) // 2)])  # 0: back
        x = torch.full((len(times),), float(start_state[0]), dtype=torch.float64)
        v = torch.full_like(x, float(start_state[1]))
        alive = torch.ones_like(x, dtype=torch.bool)
        for t in range(horizon):
            forward = (first + (times <= t).sum(1)) % 2 == 1
            push = torch.where(forward, 1.0, -1.0).to(torch.float64)
            x, v, out_back = _dynamics(x, v, push, back)
            alive &= ~out_back
            if ((x >= GOAL_POSITION) & (v >= 0) & alive).any():
                best = t + 1 if best is None else min(best, t + 1)
                break
            if best is not None and t + 1 >= best:
                break
    return best
