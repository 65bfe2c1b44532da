"""What this machine offers a run: its memory and its torch devices, checked before allocating."""

from __future__ import annotations

import os

import torch

__all__ = ["check_device", "check_memory", "physical_memory"]


def physical_memory() -> int:
    """This machine's physical memory in bytes (16 GiB where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return 16 * 2**30


def check_memory(nbytes: float, what: str, fraction: float = 0.5) -> None:
    """ValueError naming ``what`` when ``nbytes`` exceed ``fraction`` of the physical memory."""
    have = physical_memory()
    if nbytes > fraction * have:
        raise ValueError(
            f"{what} need about {nbytes / 2**30:.3g} GiB, over {fraction:.0%} of this machine's "
            f"{have / 2**30:.1f} GiB"
        )


def check_device(device: str | torch.device | None, key: str = "device") -> None:
    """ValueError unless ``device`` (None: the default) is cpu or an existing CUDA device."""
    if device is None:
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"{key} must be cpu, cuda or cuda:<n>, got {device!r}") from err
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"{key} must be cpu, cuda or cuda:<n>, got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{key}={device}, but this torch build or machine has no CUDA")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{key}={device}, but only {torch.cuda.device_count()} CUDA device(s) exist"
            )
