"""Exploration for sparse rewards: a count-based bonus from the kernel density of visited states.

With T states visited so far and M of them kept as a uniform sample m_1..m_M (a reservoir), the
pseudo-count of visits near y is the kernel density estimate scaled to T visits,

    n(y) = (T / M) sum_j k(y, m_j),

and the intrinsic reward of reaching y is r_int(y) = scale / sqrt(1 + n(y)) (the 1/sqrt(n)
bonus of count-based exploration, Strehl & Littman 2008, with Bellemare et al. 2016's pseudo-counts
from a density in place of a table). It is ``scale`` in a region never visited and falls as the
region is visited, so it decays over training by itself. The learner adds it to the training
batch's rewards (after the step judging, so neither that nor any evaluation sees it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import Tensor

from kernel_rl.registry import Registry
from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["EXPLORATIONS", "DensityBonus", "ExplorationBonus"]

#: the ``exploration`` group's options by name (``none``: no bonus)
EXPLORATIONS: Registry[ExplorationBonus] = Registry(
    "exploration", package=__package__, optional=True
)


class ExplorationBonus:
    """An intrinsic reward of states: ``bonus(y [N, d]) -> r_int [N]`` on the policy's
    (normalised) inputs, ``update_(y)`` counts visits, ``state_dict`` holds what it has seen. Each
    subclass is an option of the ``exploration`` group, registered in ``EXPLORATIONS`` under its
    ``name`` and built from its config node by ``from_config``."""

    name: ClassVar[str]
    kernel: Kernel

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        EXPLORATIONS.add(cls)

    @classmethod
    def from_config(
        cls, node: Mapping[str, Any], kernel: Kernel, generator: torch.Generator,
        device: torch.device | str,
    ) -> ExplorationBonus:  # fmt: skip
        """The option built from its ``exploration`` node, on ``kernel`` (its lengthscale's)."""
        raise NotImplementedError

    def __call__(self, y: Tensor) -> Tensor:
        raise NotImplementedError

    def update_(self, y: Tensor) -> None:
        raise NotImplementedError

    def state_dict(self) -> dict:
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        raise NotImplementedError


class DensityBonus(ExplorationBonus):
    """``bonus(y [N, d]) -> r_int [N]``; ``update_(y)`` counts visits (see the module docstring).

    Args:
        kernel: k, on the policy's (normalised) inputs.
        scale: the bonus of a state never visited, > 0 (in the env's reward units per step).
        memory: M, the visited states kept (a uniform sample of all of them).
        generator: the reservoir's draws (its state is part of ``state_dict``).
        device: where the kept states live (those of ``load_state_dict`` too).
    """

    name = "density"

    @classmethod
    def from_config(
        cls, node: Mapping[str, Any], kernel: Kernel, generator: torch.Generator,
        device: torch.device | str,
    ) -> ExplorationBonus:  # fmt: skip
        return cls(kernel, node["scale"], node["memory"], generator, device)

    def __init__(
        self,
        kernel: Kernel,
        scale: float,
        memory: int = 2048,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ):
        if not (isinstance(scale, int | float) and scale > 0 and math.isfinite(scale)):
            raise ValueError(f"the bonus scale must be a finite number > 0, got {scale!r}")
        if isinstance(memory, bool) or int(memory) != memory or memory < 1:
            raise ValueError(f"memory must be a positive integer, got {memory!r}")
        self.kernel, self.scale, self.memory = kernel, float(scale), int(memory)
        self.generator = generator if generator is not None else torch.Generator()
        self.device = torch.device(device)
        self.points: Tensor | None = None  # [<= M, d]
        self.seen = 0  # T

    def pseudo_counts(self, y: Tensor) -> Tensor:
        """n(y) [N] for y [N, d]."""
        if self.points is None:
            return y.new_zeros(y.shape[0])
        ones = self.points.new_ones(self.points.shape[0], 1)
        density = dense_kernel_sum(self.kernel, self.points, ones, y.to(self.points.dtype))
        return density[:, 0].to(y.dtype) * (self.seen / self.points.shape[0])

    def __call__(self, y: Tensor) -> Tensor:
        """r_int(y) [N] = scale / sqrt(1 + n(y))."""
        return self.scale * (1 + self.pseudo_counts(y)).rsqrt()

    @torch.no_grad()
    def update_(self, y: Tensor) -> None:
        """Count the visited states y [n, d]: the reservoir keeps a uniform sample of all the
        states seen (Vitter's Algorithm R, each draw vectorised: visit t replaces a uniform slot
        with probability M / t once the M slots are full)."""
        if y.ndim != 2 or not bool(torch.isfinite(y).all()):
            raise ValueError(f"visited states must be finite, [n, d]; got {tuple(y.shape)}")
        y = y.detach().to(self.device)
        if self.points is None:
            self.points = y.new_empty(0, y.shape[1])
        free = self.memory - self.points.shape[0]
        head, tail = y[:free], y[free:]
        self.points = torch.cat([self.points, head])
        self.seen += head.shape[0]
        if tail.shape[0]:
            t = self.seen + 1 + torch.arange(tail.shape[0], dtype=torch.float64)
            keep = torch.rand(tail.shape[0], generator=self.generator, dtype=torch.float64)
            keep = keep < self.memory / t
            slots = torch.randint(self.memory, (int(keep.sum()),), generator=self.generator)
            self.points[slots.to(self.device)] = tail[keep.to(self.device)]
            self.seen += tail.shape[0]

    def state_dict(self) -> dict:
        """The kept states, the count, the generator and the kernel's buffers (lengthscales the
        first batch may have set: ``kernel.lengthscale=auto``)."""
        return {
            "points": None if self.points is None else self.points.cpu(),
            "seen": self.seen,
            "generator": self.generator.get_state(),
            "kernel": {k: v.cpu() for k, v in self.kernel.state_dict().items()},
        }

    def load_state_dict(self, state: dict) -> None:
        points = state["points"]
        self.points = None if points is None else points.to(self.device)
        self.seen = int(state["seen"])
        self.generator.set_state(state["generator"])
        self.kernel.load_state_dict(state["kernel"])

    def __repr__(self) -> str:
        return f"DensityBonus(scale={self.scale}, memory={self.memory}, seen={self.seen})"
