"""Trajectory bookkeeping on collector batches: segments, discounted returns, step indices.

Collector batches are laid out ``[..., T]`` with time last; a trajectory ends where ``done`` is
set, and a row's end also closes the (partial) trajectory running in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Segments:
    """Trajectory structure of a flattened ``[R, T]`` batch (row-major, time last).

    Attributes:
        traj: [R*T] trajectory index of every sample, 0..n-1 (time order within each).
        step: [R*T] step index of every sample within its trajectory.
        first: [n] flat index of every trajectory's first sample.
    """

    traj: Tensor
    step: Tensor
    first: Tensor

    @property
    def num_trajectories(self) -> int:
        return self.first.numel()

    @classmethod
    def from_done(cls, done: Tensor) -> Segments:
        """From ``done`` [R, T] (bool)."""
        start = torch.zeros_like(done)
        start[:, 0] = True
        start[:, 1:] = done[:, :-1]
        start = start.reshape(-1)
        traj = start.long().cumsum(0) - 1
        idx = torch.arange(start.numel(), device=done.device)
        first = torch.zeros(int(traj[-1]) + 1, dtype=torch.long, device=done.device)
        first.scatter_reduce_(0, traj, idx, reduce="amin", include_self=False)
        return cls(traj, idx - first[traj], first)

    def sum(self, x: Tensor) -> Tensor:
        """Per-trajectory sums of a per-sample quantity x [R*T] -> [n]."""
        return torch.zeros(self.num_trajectories, dtype=x.dtype, device=x.device).index_add_(
            0, self.traj, x
        )


def discounted_returns(
    reward: Tensor, done: Tensor, gamma: float, bootstrap: Tensor | None = None
) -> Tensor:
    """Reward-to-go G_t = r_t + gamma (1 - done_t) G_{t+1}, exact (no truncated series).

    Args:
        reward, done: [R, T].
        gamma: discount in [0, 1].
        bootstrap: [R, T] value added at steps that end a trajectory without terminating it
            (a truncation or the end of a row), discounted by gamma: r_t + gamma V(y_{t+1}).

    Returns:
        [R, T], in the dtype of ``reward``.
    """
    out = torch.empty_like(reward)
    running = torch.zeros_like(reward[:, 0])
    for t in range(reward.shape[1] - 1, -1, -1):
        running = reward[:, t] + gamma * torch.where(done[:, t], 0.0, running)
        if bootstrap is not None:
            running = running + gamma * bootstrap[:, t]
        out[:, t] = running
    return out
