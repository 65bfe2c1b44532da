"""``torch.compile`` with a fallback: a function compiled on its first call, run eagerly for
good (with one warning naming why) when compilation is unavailable or fails.

``torch.compile`` is lazy: ``torch.compile(fn)`` returns at once and a graph is captured and
built on the first call (and again on a call whose guards fail: another grad mode, new shapes),
so a missing C++ compiler (inductor on a CPU) or a backend error surfaces inside a call, as
one of Dynamo's exceptions (``TorchDynamoException``: ``BackendCompilerFailed``, ``Unsupported``,
...). ``Compiled`` catches those, warns once, and runs ``fn`` itself from then on; any other
exception is ``fn``'s own and propagates (one that Dynamo meets while tracing, e.g. a shape
mismatch, comes wrapped: it falls back too, and then raises from the eager run). A Python that
``torch.compile`` refuses outright falls back at construction.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch._dynamo.exc import TorchDynamoException

__all__ = ["Compiled"]


class Compiled:
    """``fn`` through ``torch.compile(fn, **options)`` from its first call on, or ``fn`` itself
    if that call fails (see the module docstring).

    Args:
        fn: a function of tensors (no side effects a failed compiled call could leave half done).
        what: the name the fallback's warning gives (e.g. ``"the critic ensemble"``).
        options: ``torch.compile``'s keywords (``mode``, ``dynamic``, ``backend``, ...).

    Attributes:
        compiled: True while the compiled function is in use (False after a fallback).
    """

    def __init__(self, fn: Callable[..., Any], what: str, **options: Any):
        self.fn, self.what, self.compiled = fn, what, True
        try:
            self._call: Callable[..., Any] = torch.compile(fn, **options)
        except Exception as error:  # e.g. a Python version torch.compile does not support
            self._fall_back(error)

    def _fall_back(self, error: Exception) -> None:
        warnings.warn(
            f"torch.compile of {self.what} is unavailable ({type(error).__name__}: "
            f"{str(error).strip().splitlines()[0] if str(error).strip() else 'no message'}); "
            "running it eagerly",
            RuntimeWarning,
            stacklevel=3,
        )
        self.compiled = False

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if not self.compiled:
            return self.fn(*args, **kwargs)
        try:
            return self._call(*args, **kwargs)
        except TorchDynamoException as error:
            self._fall_back(error)
            return self.fn(*args, **kwargs)
