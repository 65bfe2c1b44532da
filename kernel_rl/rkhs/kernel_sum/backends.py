"""One entry point for kernel sums f(y) = sum_i a_i k(c_i, y): the exact dense sum, the kd-tree
and the cutoff grid behind one error contract, and ``auto``, which picks among them by the
crossovers measured in ``benchmarks/kernel_sum.py``.

The error contract: ``tol`` is an absolute error allowed in f (f's own units), ``atol`` the same
per unit of sum_i |a_i| (the kd-tree's native form); give one of them (both 0: exact). For every
query and output j the result is within

    max(tol, atol * sum_i |a_ij|) + rounding_j

of the exact sum of the same inputs, where ``rounding_j = rounding_error(...)[j]`` is the float
rounding of the inputs' dtype (see ``rounding_error``): about 1e-13 of s * sum_i |a_ij| in float64,
and in float32 up to eps_32 * (N + 4 (d + 4) (1 + R^2)) of it, which for N = 1e5 terms is 1e-2.
Dense and grid sums compute in the inputs' dtype; the kd-tree computes in float64 and rounds its
output once, so its rounding is far below the bound, which holds for every backend.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import ClassVar

import torch
from torch import Tensor

from kernel_rl.registry import Registry
from kernel_rl.rkhs.kernel_sum.accuracy import Ladder, tolerance_for
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, dense_kernel_sum
from kernel_rl.rkhs.kernel_sum.grid import MAX_DIM, GridSum
from kernel_rl.rkhs.kernel_sum.tree import KDTree, _kernel_code, tree_supports
from kernel_rl.rkhs.kernels import Kernel

__all__ = [
    "AUTO_MIN_EVALS",
    "AUTO_MIN_KERNELS",
    "BACKENDS",
    "accurate_sum",
    "Backend",
    "SumBackend",
    "check_terms",
    "check_tolerance",
    "kernel_sum",
    "rounding_error",
    "backend_names",
    "make_sum",
    "pick",
]

#: how a kernel sum is computed: a ``BACKENDS`` name, or ``auto`` (``pick``)
Backend = str
#: the kernel-sum backends by name
BACKENDS: Registry[SumBackend] = Registry("kernel-sum backend", package=__package__)


class SumBackend:
    """One way to compute kernel sums: ``build`` indexes the terms (centres [N, d], coefficients
    [N, A]) once and returns queries [M, d] -> [M, A] within the module's error contract at
    ``atol`` or ``tol``. Each subclass registers in ``BACKENDS`` under its ``name``."""

    name: ClassVar[str]
    #: the most input dimensions it serves (None: any)
    max_dim: ClassVar[int | None] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        BACKENDS.add(cls)

    @staticmethod
    def supports(kernel: Kernel) -> bool:
        """Whether it can sum ``kernel`` within the contract."""
        return True

    @classmethod
    def build(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, atol: float, tol: float,
        block: int,
    ) -> Callable[[Tensor], Tensor]:  # fmt: skip
        raise NotImplementedError

    @classmethod
    def ladder(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, tol: float, block: int
    ) -> Ladder:
        """One index of the terms, summed at any absolute tolerance >= ``tol`` (what
        ``accuracy.tolerance_for`` searches)."""
        raise NotImplementedError(f"the {cls.name} backend sums at no tolerance")


class Dense(SumBackend):
    """The exact sum, in blocks of ``block`` queries (``dense_kernel_sum``)."""

    name = "dense"

    @classmethod
    def build(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, atol: float, tol: float,
        block: int,
    ) -> Callable[[Tensor], Tensor]:  # fmt: skip
        return lambda q: dense_kernel_sum(kernel, centres, coefficients, q, block)


class Tree(SumBackend):
    """The kd-tree with cached node weights (paper §3.2), its tolerance per unit of sum|a|."""

    name = "tree"
    supports = staticmethod(tree_supports)

    @classmethod
    def build(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, atol: float, tol: float,
        block: int,
    ) -> Callable[[Tensor], Tensor]:  # fmt: skip
        tree = KDTree(kernel, centres, coefficients)
        total = _total(coefficients)
        per_unit = atol if tol == 0 else (tol / total if total > 0 else 0.0)
        return lambda q: tree(q, per_unit)

    @classmethod
    def ladder(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, tol: float, block: int
    ) -> Ladder:
        tree, total = KDTree(kernel, centres, coefficients), max(_total(coefficients), 1e-300)
        return Ladder(
            values=lambda q, tols: torch.stack([tree(q, t / total) for t in tols]),
            at=lambda t: functools.partial(tree, atol=t / total),
        )


class Grid(SumBackend):
    """The cutoff grid (``GridSum``), for d <= ``MAX_DIM``, its tolerance absolute."""

    name = "grid"
    max_dim = MAX_DIM
    supports = staticmethod(tree_supports)

    @classmethod
    def build(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, atol: float, tol: float,
        block: int,
    ) -> Callable[[Tensor], Tensor]:  # fmt: skip
        return GridSum(
            kernel, centres, coefficients, tol if tol > 0 else atol * _total(coefficients)
        )

    @classmethod
    def ladder(
        cls, kernel: Kernel, centres: Tensor, coefficients: Tensor, tol: float, block: int
    ) -> Ladder:
        grid = GridSum(kernel, centres, coefficients, tol, cells_per_radius=LADDER_CELLS)
        return Ladder(grid.partial_sums, grid.at)


#: the ladder's grid is cut this finely at its tightest tolerance, so that the looser one chosen
#: (a smaller radius) still has cells well inside its radius
LADDER_CELLS = 4


def _total(coefficients: Tensor) -> float:
    """max_j sum_i |a_ij| (0 with no terms)."""
    if not coefficients.numel():
        return 0.0
    return float(coefficients.abs().sum(0, dtype=torch.float64).max())


def backend_names() -> tuple[str, ...]:
    """The names ``backend`` accepts: the registered backends and ``auto``."""
    return (*BACKENDS.names(), "auto")


#: ``auto`` takes the grid from this many kernel evaluations (N * M) on, per d: below it, building
#: the grid and its per-cell loop cost more than they save (the crossover that
#: ``python benchmarks/kernel_sum.py --crossover`` measures; its figures: docs/measurements.md).
AUTO_MIN_EVALS = {1: 10**8, 2: 10**8, 3: 3 * 10**8}
#: ... and from this many centres on: with few centres and many queries (a 625-kernel direction
#: at 1e6 samples) the grid's per-cell loop costs more than the dense sum (measured by
#: benchmarks/update_cost.py; the figures: docs/measurements.md)
AUTO_MIN_KERNELS = 10_000


def check_tolerance(backend: str, atol: float, tol: float) -> None:
    """ValueError unless ``backend`` is known and ``atol``, ``tol`` are finite, >= 0, not both > 0."""
    if backend not in backend_names():
        raise ValueError(f"backend must be one of {list(backend_names())}, got {backend!r}")
    for name, value in (("atol", atol), ("tol", tol)):
        if not (value >= 0 and math.isfinite(value)):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if atol > 0 and tol > 0:
        raise ValueError(f"give atol (per unit of sum|a|) or tol (in f), not both: {atol}, {tol}")


def rounding_error(
    kernel: Kernel, centres: Tensor, coefficients: Tensor, queries: Tensor
) -> Tensor:
    """The rounding term of the error contract, per output [A] (float64):

        eps * (N + 4 (d + 4) (1 + R^2)) * s * sum_i |a_ij|,

    with eps the machine epsilon of the inputs' dtype, N the number of centres, d the dimension,
    R the largest scaled norm |x / lengthscale| among the centres and queries, and s the kernel's
    output scale (every k <= s). Where it comes from (u = eps / 2): the scaled inputs carry a
    relative error of 2u; the RBF's exponent -r^2 / 2, formed as a.b - |a|^2/2 - |b|^2/2 by one
    matmul, then errs by at most u (4 d + 12) R^2, and the other profiles' distances r (by
    differences) by u (d + 6) (1 + R^2), magnified at most sqrt(5)-fold by log k; exp and the output
    scale add a few u. So each term's relative error is below eps * 4 (d + 4) (1 + R^2), and a sum
    of N products, in any order, adds at most gamma_N ~ N u of sum_i |k_i a_i| <= s sum_i |a_i|.
    It is a worst case: typical errors are sqrt(N) times smaller.

    Args:
        kernel: a kernel the approximate backends serve (``tree_supports``).
        centres: [N, d]; coefficients: [N, A]; queries: [M, d].
    """
    lengthscale, _, outscale = _kernel_code(kernel)
    n, d = centres.shape
    eps = torch.finfo(centres.dtype).eps
    scale = lengthscale.to(torch.float64).expand(d)
    r2 = max(
        float((x.to(torch.float64) / scale).pow(2).sum(-1).max()) if x.numel() else 0.0
        for x in (centres, queries)
    )
    total = coefficients.to(torch.float64).abs().sum(0)
    return eps * (n + 4 * (d + 4) * (1 + r2)) * outscale * total


def check_terms(centres: Tensor, coefficients: Tensor, queries: Tensor) -> None:
    """ValueError unless centres [N, d], coefficients [N, A] and queries [M, d] are tensors of
    one floating dtype and one device, and finite (a NaN weight would make the grid's cutoff,
    and so every sum, silently wrong)."""
    named = {"centres": centres, "coefficients": coefficients, "queries": queries}
    for name, x in named.items():
        if not isinstance(x, Tensor) or x.ndim != 2 or not x.is_floating_point():
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a 2-D floating tensor, got {shape}")
    if coefficients.shape[0] != centres.shape[0] or queries.shape[1] != centres.shape[1]:
        raise ValueError(
            f"centres {tuple(centres.shape)}, coefficients {tuple(coefficients.shape)} and "
            f"queries {tuple(queries.shape)} must be [N, d], [N, A] and [M, d]"
        )
    if len({x.dtype for x in named.values()}) > 1 or len({x.device for x in named.values()}) > 1:
        raise ValueError(
            "centres, coefficients and queries must share one dtype and device, got "
            + ", ".join(f"{n} {x.dtype} on {x.device}" for n, x in named.items())
        )
    for name, x in named.items():
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} must be finite (found NaN or inf)")


def pick(backend: str, kernel: Kernel, n: int, m: int, d: int, device: torch.device,
         approximate: bool) -> str:  # fmt: skip
    """The backend that runs: ``backend`` itself unless ``"auto"``, which takes the grid for an
    approximate sum (a tolerance > 0) of a stationary kernel on the CPU with d <= 3 and
    N >= ``AUTO_MIN_KERNELS`` and N * M >= ``AUTO_MIN_EVALS[d]``, and dense otherwise. At the
    same achieved error ``benchmarks/kernel_sum.py`` finds the grid faster than the tree for
    d <= 2 at large N and slower at d = 3 (there ask for ``"tree"``), and nothing here faster
    than dense beyond d = 3."""
    if backend != "auto":
        return backend
    grid = (
        approximate
        and device.type == "cpu"
        and d <= Grid.max_dim
        and n >= AUTO_MIN_KERNELS
        and n * m >= AUTO_MIN_EVALS[d]
        and Grid.supports(kernel)
    )
    return Grid.name if grid else Dense.name


def make_sum(
    name: str, kernel: Kernel, centres: Tensor, coefficients: Tensor, atol: float, tol: float,
    block: int = DEFAULT_BLOCK,
) -> Callable[[Tensor], Tensor]:  # fmt: skip
    """queries [M, d] -> [M, A] by the backend ``name`` (not ``auto``), its index built once
    over ``centres`` [N, d] and ``coefficients`` [N, A]."""
    return BACKENDS.get(name).build(kernel, centres, coefficients, atol, tol, block)


def kernel_sum(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    queries: Tensor,
    *,
    backend: Backend = "auto",
    atol: float = 0.0,
    tol: float = 0.0,
    rtol: float = 0.0,
    block: int = DEFAULT_BLOCK,
) -> Tensor:
    """sum_i coefficients[i] k(centres[i], queries[j]) [M, A] within the error contract of the
    module's docstring: max(tol, atol * sum_i |a_ij|) + ``rounding_error`` (with the defaults,
    exact up to that rounding); centres [N, d], coefficients [N, A], queries
    [M, d]. ``auto`` picks as ``pick`` says.

    ``rtol`` asks for an accuracy instead of a tolerance: a relative RMS error over the queries
    of at most ``rtol`` (against the RMS of f), met on the data at hand by the loosest tolerance
    that achieves it on a sample of exactly computed queries (``accuracy.tolerance_for``; the
    bound's tolerance rtol * RMS(f) where nothing looser does). Give one of atol, tol, rtol."""
    check_tolerance(backend, atol, tol)
    if not (rtol >= 0 and math.isfinite(rtol)):
        raise ValueError(f"rtol must be finite and >= 0, got {rtol}")
    if rtol > 0 and (atol > 0 or tol > 0):
        raise ValueError(f"give one of atol, tol and rtol, got {atol}, {tol}, {rtol}")
    check_terms(centres, coefficients, queries)
    n, d = centres.shape
    approximate = atol > 0 or tol > 0 or rtol > 0
    name = pick(backend, kernel, n, queries.shape[0], d, centres.device, approximate)
    if rtol > 0:
        return accurate_sum(name, kernel, centres, coefficients, queries, rtol, block)(queries)
    return make_sum(name, kernel, centres, coefficients, atol, tol, block)(queries)


def accurate_sum(
    name: str, kernel: Kernel, centres: Tensor, coefficients: Tensor, queries: Tensor,
    rtol: float, block: int = DEFAULT_BLOCK,
) -> Callable[[Tensor], Tensor]:  # fmt: skip
    """queries [M, d] -> [M, A] by the backend ``name`` at the loosest tolerance whose relative
    RMS error on probes drawn from ``queries`` is within ``rtol`` (``accuracy.tolerance_for``),
    its index built once over ``centres`` [N, d] and ``coefficients`` [N, A]; the dense sum for
    ``dense`` or where only an exact sum does."""
    if name != Dense.name:
        backend = BACKENDS.get(name)
        met = tolerance_for(kernel, centres, coefficients, queries, rtol,
                            lambda t: backend.ladder(kernel, centres, coefficients, t, block))  # fmt: skip
        if met.built is not None:
            return met.built
    return make_sum(Dense.name, kernel, centres, coefficients, 0.0, 0.0, block)
