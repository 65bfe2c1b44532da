"""Vector-valued functions in a Reproducing Kernel Hilbert Space.

f(y) = sum_{i < n} a_i k(c_i, y), with centres c_i in R^d and coefficients a_i in R^A: one scalar
function per output (per action for a softmax policy). The RKHS of such functions is H^A, with
<f, g>_H = sum_{i,j} a_i . b_j k(c_i, c'_j).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable

import torch
from torch import Tensor, nn

from kernel_rl.resources import check_device, check_memory
from kernel_rl.rkhs.kernel_sum.backends import (
    BACKENDS,
    Backend,
    accurate_sum,
    check_tolerance,
    make_sum,
    pick,
)
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, inner_product
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["Backend", "MAX_CAPACITY", "RKHSFunction"]

#: the most kernels a function may hold: far above any run a machine can hold, so that a typo
#: (1e12) fails here and not in an allocation
MAX_CAPACITY = 100_000_000


class RKHSFunction(nn.Module):
    """f(y) = sum_i a_i k(c_i, y) held in fixed-capacity buffers.

    ``centres`` [capacity, d] and ``coefficients`` [capacity, A] are buffers of a fixed shape and
    ``count`` says how many rows are live. Every update writes in place, so the module can be
    shared with torchrl's multi-process collectors (whose weight sync copies tensors in place)
    and memory is bounded by the capacity (the kernel budget).

    Args:
        kernel: the reproducing kernel k.
        input_dim: d, the dimension of the points y.
        output_dim: A, the number of scalar functions.
        capacity: the most kernels the function can hold.
        block: Gram entries materialised at a time during evaluation.
        dtype, device: of the buffers; queries are cast to this dtype.
        backend: ``"dense"`` (exact, chunked, CPU or CUDA), ``"tree"`` (a kd-tree on the CPU),
            ``"grid"`` (exact terms within a cutoff radius, none beyond; d <= 3, CPU or CUDA) or
            ``"auto"`` (the grid for many kernels and queries on the CPU with a tolerance > 0,
            dense otherwise; the repr says which it used last). The approximate backends need a
            stationary kernel and keep the error contract below.
        atol, tol: the error allowed, per unit of sum_i |a_i| (``atol``) or in f's own units
            (``tol``); one of them, both 0 for exact sums. Every query and output of f is then
            within max(tol, atol * sum_i |a_i|) + rounding of the exact sum, the rounding of the
            buffers' dtype being ``kernel_sum.backends.rounding_error`` (float32: up to
            eps_32 (N + 4 (d + 4) (1 + R^2)) s sum_i |a_i|, R the largest scaled norm of a centre
            or query, s the kernel's output scale; float64 for sums that must be tighter).
        rtol: instead of a tolerance, an accuracy: the relative RMS error of f over the queries
            (against f's RMS), met by the loosest tolerance that achieves it on a sample of
            the first queries after the terms change, computed exactly
            (``kernel_sum.accuracy.tolerance_for``; exact sums where none does).
    """

    centres: Tensor
    coefficients: Tensor
    count: Tensor

    def __init__(
        self,
        kernel: Kernel,
        input_dim: int,
        output_dim: int = 1,
        capacity: int = 10_000,
        block: int = DEFAULT_BLOCK,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        backend: Backend = "dense",
        atol: float = 0.0,
        tol: float = 0.0,
        rtol: float = 0.0,
    ):
        super().__init__()
        if not isinstance(kernel, Kernel):
            raise TypeError(f"kernel must be a kernel_rl Kernel, got {type(kernel).__name__}")
        for name, value in (
            ("input_dim", input_dim), ("output_dim", output_dim), ("capacity", capacity),
            ("block", block),
        ):  # fmt: skip
            ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            if not (ok and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if capacity > MAX_CAPACITY:
            raise ValueError(f"capacity must be <= {MAX_CAPACITY:g} kernels, got {capacity}")
        dtype = dtype or torch.get_default_dtype()
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating torch dtype, got {dtype!r}")
        check_device(device)
        itemsize = torch.empty((), dtype=dtype).element_size()
        check_memory(capacity * (input_dim + output_dim) * itemsize, f"capacity={capacity} kernels")
        if kernel.input_dim is not None and kernel.input_dim != input_dim:
            raise ValueError(f"input_dim={input_dim} but the kernel has d={kernel.input_dim}")
        check_tolerance(backend, atol, tol)
        if not (isinstance(rtol, int | float) and 0 <= rtol < 1):
            raise ValueError(f"rtol must be a number in [0, 1), got {rtol!r}")
        if rtol > 0 and (atol > 0 or tol > 0):
            raise ValueError(f"give one of atol, tol and rtol, got {atol}, {tol}, {rtol}")
        if backend != "auto":
            chosen = BACKENDS.get(backend)
            if not chosen.supports(kernel):
                raise ValueError(
                    f"backend={backend!r} cannot sum {type(kernel).__name__} within its bound "
                    "(the tree and the grid need a stationary kernel)"
                )
            if chosen.max_dim is not None and input_dim > chosen.max_dim:
                raise ValueError(
                    f"backend={backend!r} serves d <= {chosen.max_dim}, got input_dim={input_dim}"
                )
        self.kernel = kernel.to(device)
        self.block = int(block)
        self.backend, self.atol, self.tol = backend, float(atol), float(tol)
        self.rtol = float(rtol)
        self.last_backend: str | None = None
        # the last index (tree or grid) with its backend and a copy of the terms it was built on:
        # rebuilt whenever the terms differ, however they were written (our methods,
        # load_state_dict, a collector's in-place sync)
        self._index: tuple[str, Tensor, Tensor, Callable[[Tensor], Tensor]] | None = None
        self.register_buffer(
            "centres", torch.zeros(capacity, input_dim, dtype=dtype, device=device)
        )
        self.register_buffer(
            "coefficients", torch.zeros(capacity, output_dim, dtype=dtype, device=device)
        )
        self.register_buffer("count", torch.zeros((), dtype=torch.long, device=device))

    # ------------------------------------------------------------------ shape
    @property
    def input_dim(self) -> int:
        return self.centres.shape[1]

    @property
    def output_dim(self) -> int:
        return self.coefficients.shape[1]

    @property
    def capacity(self) -> int:
        return self.centres.shape[0]

    @property
    def num_kernels(self) -> int:
        return int(self.count)

    @property
    def active_centres(self) -> Tensor:
        """The live centres, [n, d] (a view)."""
        return self.centres[: self.num_kernels]

    @property
    def active_coefficients(self) -> Tensor:
        """The live coefficients, [n, A] (a view)."""
        return self.coefficients[: self.num_kernels]

    def like(self, capacity: int | None = None) -> RKHSFunction:
        """An empty function with the same kernel, dims, dtype and device."""
        return RKHSFunction(
            self.kernel,
            self.input_dim,
            self.output_dim,
            capacity=capacity or self.capacity,
            block=self.block,
            dtype=self.centres.dtype,
            device=self.centres.device,
            backend=self.backend,
            atol=self.atol,
            tol=self.tol,
            rtol=self.rtol,
        )

    # ------------------------------------------------------------- evaluation
    def forward(self, y: Tensor) -> Tensor:
        """f(y): y [..., d] -> [..., A]; 0 for an empty function. y is a real tensor on f's
        device, finite (ValueError or TypeError otherwise); FloatingPointError if the kernel
        arithmetic overflows (|y| near the square root of the dtype's largest number)."""
        if not isinstance(y, Tensor):
            raise TypeError(f"y must be a torch.Tensor, got {type(y).__name__}")
        if y.ndim == 0 or y.shape[-1] != self.input_dim:
            raise ValueError(f"y must have last dimension d={self.input_dim}, got {tuple(y.shape)}")
        if y.is_complex() or y.dtype == torch.bool:
            raise TypeError(f"y must be real numbers, got dtype {y.dtype}")
        if y.device != self.centres.device:
            raise ValueError(f"y is on {y.device}, f on {self.centres.device}")
        if not torch.isfinite(y).all():
            raise ValueError("y contains NaN or inf")
        flat = y.reshape(-1, self.input_dim).to(self.centres.dtype)
        c, a = self.active_centres, self.active_coefficients
        self.last_backend = name = pick(
            self.backend, self.kernel, c.shape[0], flat.shape[0], self.input_dim,
            c.device, self.atol > 0 or self.tol > 0 or self.rtol > 0,
        )  # fmt: skip
        if name == "dense":
            out = make_sum(name, self.kernel, c, a, 0.0, 0.0, self.block)(flat)
        else:
            t = self._index
            if (
                t is None
                or t[0] != name
                or t[1].shape != c.shape
                or not (torch.equal(t[1], c) and torch.equal(t[2], a))
            ):
                t = self._index = (name, c.clone(), a.clone(), self._build(name, c, a, flat))
            out = t[3](flat)
        if not torch.isfinite(out).all():  # finite terms and inputs: the arithmetic overflowed
            raise FloatingPointError(
                f"f(y) is not finite for finite y and terms: the kernel arithmetic overflowed in "
                f"{flat.dtype} (|y| up to {float(flat.abs().max()):.3g}, {self.kernel}); large "
                "inputs need float64 or normalised observations"
            )
        return out.reshape(*y.shape[:-1], self.output_dim)

    def _build(
        self, name: str, c: Tensor, a: Tensor, queries: Tensor
    ) -> Callable[[Tensor], Tensor]:
        """The index of the terms (c, a) for backend ``name``: at the tolerance given, or (with
        ``rtol``) at the loosest one whose relative RMS error on a sample of these queries is
        within rtol (``kernel_sum.accuracy.tolerance_for``; exact where none is), kept until
        the terms change."""
        if self.rtol == 0:
            return make_sum(name, self.kernel, c, a, self.atol, self.tol, self.block)
        return accurate_sum(name, self.kernel, c, a, queries, self.rtol, self.block)

    def inner(self, other: RKHSFunction) -> Tensor:
        """<f, g>_H = sum_j b_j . f(c'_j), a scalar tensor; exact whatever the backend."""
        if not isinstance(other, RKHSFunction):
            raise TypeError(f"other must be an RKHSFunction, got {type(other).__name__}")
        if (other.input_dim, other.output_dim) != (self.input_dim, self.output_dim):
            raise ValueError("functions differ in input or output dimension")
        return inner_product(
            self.kernel,
            self.active_centres,
            self.active_coefficients,
            other.active_centres.to(self.centres),
            other.active_coefficients.to(self.centres),
            self.block,
        )

    def norm(self) -> Tensor:
        """||f||_H = sqrt(a^T K a), a scalar tensor."""
        return self.inner(self).clamp_min(0).sqrt()

    # ---------------------------------------------------------------- updates
    def _check_terms(self, centres: Tensor, coefficients: Tensor) -> tuple[Tensor, Tensor]:
        if centres.ndim != 2 or centres.shape[1] != self.input_dim:
            raise ValueError(f"centres must be [n, {self.input_dim}], got {tuple(centres.shape)}")
        if coefficients.shape != (centres.shape[0], self.output_dim):
            raise ValueError(
                f"coefficients must be [{centres.shape[0]}, {self.output_dim}], "
                f"got {tuple(coefficients.shape)}"
            )
        if not (torch.isfinite(centres).all() and torch.isfinite(coefficients).all()):
            raise ValueError("centres and coefficients must be finite (found NaN or inf)")
        like = self.centres
        return centres.to(like), coefficients.to(like)

    @torch.no_grad()
    def add_(self, centres: Tensor, coefficients: Tensor) -> RKHSFunction:
        """Append kernel terms: f <- f + sum_j b_j k(c'_j, .). centres [m, d], coefficients [m, A]."""
        centres, coefficients = self._check_terms(centres, coefficients)
        n, m = self.num_kernels, centres.shape[0]
        if n + m > self.capacity:
            raise ValueError(
                f"adding {m} kernels to {n} exceeds capacity={self.capacity}: compress first "
                "(kernel_rl.rkhs.compression) or raise the capacity"
            )
        self.centres[n : n + m] = centres
        self.coefficients[n : n + m] = coefficients
        self.count.add_(m)
        return self

    @torch.no_grad()
    def assign_(self, centres: Tensor, coefficients: Tensor) -> RKHSFunction:
        """Replace every term by the given ones (in place, same buffers)."""
        centres, coefficients = self._check_terms(centres, coefficients)
        if centres.shape[0] > self.capacity:
            raise ValueError(
                f"{centres.shape[0]} kernels exceed capacity={self.capacity}: compress first "
                "(kernel_rl.rkhs.compression) or raise the capacity"
            )
        self.clear_()
        return self.add_(centres, coefficients)

    @torch.no_grad()
    def copy_(self, other: RKHSFunction) -> RKHSFunction:
        """Make this function equal to ``other`` (in place)."""
        return self.assign_(other.active_centres, other.active_coefficients)

    @torch.no_grad()
    def clear_(self) -> RKHSFunction:
        """f <- 0."""
        self.centres.zero_()
        self.coefficients.zero_()
        self.count.zero_()
        return self

    def extra_repr(self) -> str:
        return (
            f"input_dim={self.input_dim}, output_dim={self.output_dim}, "
            f"num_kernels={self.num_kernels}, capacity={self.capacity}, backend={self.backend}"
            + (
                f"(last: {self.last_backend})"
                if self.backend == "auto" and self.last_backend
                else ""
            )
            + (f", atol={self.atol}" if self.backend != "dense" and self.atol else "")
            + (f", tol={self.tol}" if self.backend != "dense" and self.tol else "")
        )
