"""Stable-Baselines3's view of a project env: ``n_envs`` copies stepped at once as one batch.

SB3's ``make_vec_env`` steps ``n_envs`` gymnasium copies one by one (``DummyVecEnv``), each a
``TorchEnvAsGym`` of batch 1, so every env step pays torchrl's per-call overhead (0.5 ms under
cProfile: 33 s of a 58 s PPO training of 65,536 steps on the paper's Mountain Car; unprofiled,
this view trained the same in 16 s, 2026-12-22). ``BatchedVecEnv`` holds one
``BatchedTorchEnv`` of batch ``n_envs`` and steps it once per vector step, with SB3's semantics:
done copies are reset at once (a partial ``"_reset"``), their last observation is in
``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` says whether the
episode was cut by the horizon rather than ended.

Batch-dependent options keep their batch meaning: with ``start="mixed"`` the first half of the
copies starts at the fixed start and the rest explores, as in the kernel learner's batch (a
batch-1 copy would always explore: half of 1 is 0).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv
from tensordict import TensorDict

from kernel_rl.envs.base import BatchedTorchEnv
from kernel_rl.envs.gym_adapter import gym_spaces


class BatchedVecEnv(VecEnv):
    """``n_envs`` copies of ``env_cls(**kwargs)`` as one batch, seeded by ``seed``.

    Args:
        env_cls: a project env class (``kernel_rl.envs.GYM_IDS``).
        n_envs: number of copies (the batch size).
        seed: seed of the batch's generator (None: drawn from torch's).
        **kwargs: the env's options (``batch_size`` is ``n_envs``).
    """

    def __init__(
        self, env_cls: type[BatchedTorchEnv], n_envs: int, seed: int | None = None, **kwargs: Any
    ):
        if "batch_size" in kwargs:
            raise ValueError(
                "batch_size is set by BatchedVecEnv (n_envs), not by the env's options"
            )
        self.env = env_cls(batch_size=n_envs, seed=seed, **kwargs)
        super().__init__(n_envs, *gym_spaces(self.env))
        self._td: TensorDict | None = None
        self._actions: np.ndarray | None = None

    def _observation(self, td: TensorDict) -> np.ndarray:
        return td["observation"].cpu().numpy().astype(np.float32)

    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        if seed is not None:  # VecEnv.seed(s) asks copy i for s + i: one generator takes s
            self.env.set_seed(seed)
        self._reset_seeds()
        self._reset_options()
        self._td = self.env.reset()
        return self._observation(self._td)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions).reshape(self.num_envs)
        if not all(self.action_space.contains(int(a)) for a in actions):
            raise ValueError(f"actions {actions!r} are not all in {self.action_space}")
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        if self._td is None or self._actions is None:
            raise RuntimeError("step before reset, or step_wait before step_async")
        action = torch.as_tensor(self._actions, dtype=torch.long, device=self.env.device)
        nxt = self.env.step(self._td.set("action", action))["next"]
        obs = self._observation(nxt)
        reward = nxt["reward"][:, 0].cpu().numpy().astype(np.float32)
        terminated = nxt["terminated"][:, 0].cpu().numpy()
        truncated = nxt["truncated"][:, 0].cpu().numpy()
        done = terminated | truncated
        infos: list[dict] = [
            {"TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
            for i in range(self.num_envs)
        ]
        if done.any():
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = obs[i].copy()
            mask = torch.as_tensor(done, device=self.env.device).unsqueeze(-1)
            fresh = self.env.reset(TensorDict({"_reset": mask}, batch_size=self.env.batch_size))
            # torchrl fills the copies that were not reset with zeros: take only the reset ones
            obs = np.where(done[:, None], self._observation(fresh), obs)
        self._td = nxt
        return obs, reward, done, infos

    def close(self) -> None:
        self.env.close()

    # the copies are one batch: there is no per-copy env to reach into
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = None if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise NotImplementedError("the copies share one batched env: set it on .env")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        raise NotImplementedError("the copies share one batched env: call it on .env")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
