"""Wall seconds per named phase of an update, charged honestly on CUDA too.

CUDA kernels run asynchronously: a host clock read after launching them measures the launch,
not the work. ``Stopwatch`` synchronises the device before each reading, so every phase is
charged the kernels it launched (on CPU the synchronisation is a no-op).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["Stopwatch"]


class Stopwatch:
    """``with watch("critic"): ...`` adds the block's wall seconds to ``watch.seconds["critic"]``.

    Args:
        device: the device whose queued work a reading waits for (CUDA only).
    """

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.seconds: dict[str, float] = {}

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        start = self._now()
        try:
            yield
        finally:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + self._now() - start

    def metrics(self, prefix: str = "time/") -> dict[str, float]:
        """``{prefix + phase + "_s": seconds}`` of every phase timed so far."""
        return {f"{prefix}{phase}_s": s for phase, s in self.seconds.items()}
