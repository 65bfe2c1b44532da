"""A gymnasium view of a project env (one copy), so it can be made by id and used anywhere."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from kernel_rl.envs.base import BatchedTorchEnv


def gym_spaces(env: BatchedTorchEnv) -> tuple[gym.spaces.Box, gym.spaces.Discrete]:
    """The gymnasium spaces of one copy of ``env``: its ``"observation"`` entry as a float32
    ``Box`` of shape (d,) and its actions as ``Discrete``."""
    spec = env.observation_spec["observation"]
    low = getattr(spec.space, "low", None)
    observation_space = gym.spaces.Box(
        low=-np.inf if low is None else spec.space.low[0].cpu().numpy(),
        high=np.inf if low is None else spec.space.high[0].cpu().numpy(),
        shape=(spec.shape[-1],),
        dtype=np.float32,
    )
    return observation_space, gym.spaces.Discrete(int(env.action_spec.space.n))


class TorchEnvAsGym(gym.Env):
    """Wraps a ``BatchedTorchEnv`` class (built with batch 1) as a ``gymnasium.Env``.

    Observations are the env's ``"observation"`` entry as float32 arrays; actions are ``Discrete``
    indices; the other observation entries (e.g. ``log_wealth``) go to ``info``.
    """

    metadata = {"render_modes": []}

    def __init__(self, env_cls: type[BatchedTorchEnv], **kwargs: Any):
        kwargs.pop("batch_size", None)
        self.env = env_cls(batch_size=1, **kwargs)
        self.observation_space, self.action_space = gym_spaces(self.env)
        self._td = None

    def _split(self, td) -> tuple[np.ndarray, dict]:
        obs = td["observation"][0].cpu().numpy()
        info = {
            k: td[k][0].cpu().numpy()
            for k in self.env.observation_spec.keys()
            if k != "observation"
        }
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        self._td = self.env.reset()
        return self._split(self._td)

    def step(self, action):
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self._td.set("action", torch.tensor([int(action)], device=self.env.device))
        nxt = self.env.step(self._td)["next"]
        self._td = nxt
        obs, info = self._split(nxt)
        return (
            obs,
            float(nxt["reward"][0, 0]),
            bool(nxt["terminated"][0, 0]),
            bool(nxt["truncated"][0, 0]),
            info,
        )
