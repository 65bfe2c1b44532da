"""Evaluation of a kernel policy: seeded episodes, greedy or stochastic, with the task's metrics.

The env's task adds its own metrics (``envs.task_of``): Mountain Car the goal rate and the greedy
steps to the goal, the portfolio the modified Sharpe ratio of the policy, buy-and-hold and the
best fixed level on the same held-out paths. The CLI is ``kernel_rl.evaluate``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

from kernel_rl.envs import task_of
from kernel_rl.policy import check_fits

__all__ = ["Evaluator", "OBJECTIVES", "discounted_return", "first_episode_mask", "rollout_episodes"]

#: the evaluation metrics ``run()`` may return as its objective (``eval.objective``)
OBJECTIVES = ("return", "discounted_return")


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """[B, T] mask of each row's first episode (its steps up to and including the first done)."""
    done = done.reshape(done.shape[0], done.shape[1]).long()
    return (done.cumsum(1) - done) == 0


def discounted_return(reward: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """sum_t gamma^t r_t over each row's ``mask``ed steps (its first episode): [B, T] -> [B].

    Unlike the plain sum it ranks a faster success above a slower one: with Mountain Car's +1 at
    the goal it is gamma^(steps to the goal - 1)."""
    t = torch.arange(reward.shape[1], device=reward.device, dtype=torch.float64)
    return (torch.where(mask, reward.double(), 0) * gamma**t).sum(1)


@torch.no_grad()
def rollout_episodes(actor: ProbabilisticActor, env, steps: int, greedy: bool) -> TensorDictBase:
    """One episode per env copy: a [B, steps] rollout with the first-episode mask under
    ``("collector", "mask")``."""
    mode = ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM
    with set_exploration_type(mode):
        td = env.rollout(steps, actor, break_when_any_done=False)
    td.set(("collector", "mask"), first_episode_mask(td["next", "done"]))
    return td


class Evaluator:
    """Seeded evaluation episodes of a policy on a prebuilt evaluation env.

    Every call reseeds torch and the env with ``eval.seed`` (so a checkpoint evaluated again, e.g.
    by ``python -m kernel_rl.evaluate``, gives the same figures) and runs ``eval.episodes``
    episodes in parallel, at most ``env.max_steps`` steps each; a greedy evaluation of a
    deterministic task (``Task.deterministic``, e.g. Mountain Car from its fixed start) runs one
    episode, since every copy would repeat it. Returns the mean return, discounted return (by
    ``eval.gamma``, default ``algorithm.gamma``) and episode length plus the task's own metrics
    (``envs.task_of(env).metrics``).

    Args:
        cfg: the run config (``eval.*``, ``env.max_steps``).
        make_env: builds the evaluation env for a batch size (called once per size).
    """

    def __init__(self, cfg: DictConfig, make_env: Callable[[int], EnvBase]):
        self.cfg, self.make_env = cfg, make_env
        probe = make_env(1)
        self.task = task_of(probe)
        self.envs: dict[int, EnvBase] = {1: probe}

    def _env(self, n: int) -> EnvBase:
        if n not in self.envs:
            self.envs[n] = self.make_env(n)
        return self.envs[n]

    @torch.no_grad()
    def __call__(self, actor: ProbabilisticActor, greedy: bool | None = None) -> dict:
        cfg = self.cfg
        greedy = cfg.eval.greedy if greedy is None else greedy
        n = 1 if greedy and self.task.deterministic else cfg.eval.episodes
        env = self._env(n)
        check_fits(actor, env)
        env.set_seed(cfg.eval.seed)
        torch.manual_seed(cfg.eval.seed)
        td = rollout_episodes(actor, env, cfg.env.max_steps, greedy)
        mask = td["collector", "mask"]
        reward = td["next", "reward"].reshape(mask.shape)
        gamma = cfg.algorithm.gamma if cfg.eval.gamma is None else cfg.eval.gamma
        out = {
            "return": float(torch.where(mask, reward, 0).sum(1).mean()),
            "discounted_return": float(discounted_return(reward, mask, gamma).mean()),
            "episode_length": float(mask.sum(1).double().mean()),
            "episodes": n,
        }
        out.update(self.task.metrics(td, mask, cfg.eval.seed))
        return out
