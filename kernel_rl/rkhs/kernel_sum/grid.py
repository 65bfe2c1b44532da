"""Kernel sums with a cutoff radius on a grid of cells: exact terms near, none far (d <= 3).

A stationary kernel's value falls below any eps beyond some radius r(eps). The centres are
sorted into cubic cells of side s (in scaled coordinates z = c / lengthscale) and the queries
grouped by cell; each query cell sums, exactly and by dense blocks of the Gram matrix, the
centres of the cells within ceil(r / s) cells of it. A centre left out is in a cell at least
ceil(r / s) cells away along some axis, so at distance >= r from every query of the cell, and
contributes at most k(r) |a_i|. For every query and output j:

    |f_grid(y)_j - f(y)_j| <= k(r) * sum_{i left out} |a_ij| <= k(r) * sum_i |a_ij| <= tol,

with r the smallest radius at which k(r) * sum_i |a_ij| <= tol for every output (``tol`` is an
absolute error in f's own units; ``tol = 0`` takes every centre: the dense sum). The near terms
are computed by the dense backend's Gram blocks in the centres' dtype (CPU or CUDA), so on top
of ``tol`` they carry that dtype's rounding, ``kernel_sum.backends.rounding_error``: negligible in
float64, in float32 up to eps_32 (N + 4 (d + 4) (1 + R^2)) s sum_i |a_ij| (R: the largest scaled
norm of a centre or query, s: the kernel's output scale); a ``tol`` below that floor buys nothing.
The work is the number of (query, centre) pairs within about r, against N * M for dense.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor

from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum
from kernel_rl.rkhs.kernel_sum.tree import _kernel_code, _profile_sq
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["GridSum", "cutoff_radius"]

#: the largest dimension the grid serves: the neighbourhood of a cell has (2k + 1)^d cells
MAX_DIM = 3


def cutoff_radius(kernel: Kernel, eps: float) -> float:
    """The smallest r (in lengthscales) with k(r) <= eps for the kernel's radial profile (inf
    for eps <= 0, 0 when even k(0) <= eps)."""
    _, code, outscale = _kernel_code(kernel)
    if eps <= 0:
        return math.inf
    if outscale <= eps:
        return 0.0
    lo, hi = 0.0, 1.0
    while outscale * _profile_sq(code, hi * hi) > eps:
        lo, hi = hi, 2 * hi
    for _ in range(60):  # bisection on a non-increasing profile
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if outscale * _profile_sq(code, mid * mid) > eps else (lo, mid)
    return hi


class GridSum:
    """f = sum_i a_i k(c_i, .) on a grid of cells, evaluated within ``tol`` of f for every
    query and output (see the module's docstring).

    Args:
        kernel: a stationary kernel (or a positive scaling of one), with a radial profile the
            tree backend knows (RBF, Laplacian, Matern 3/2, 5/2).
        centres: [N, d], d <= 3.
        coefficients: [N, A].
        tol: the absolute error allowed in f, >= 0 (0: exact), on top of the dtype's rounding.
        cells_per_radius: cells across the cutoff radius (2: a query cell sums a block of
            5^d cells, about 2.5x (d = 2) the cutoff disc's area).
    """

    def __init__(
        self,
        kernel: Kernel,
        centres: Tensor,
        coefficients: Tensor,
        tol: float,
        cells_per_radius: int = 2,
    ):
        if not (tol >= 0 and math.isfinite(tol)):
            raise ValueError(f"tol must be finite and >= 0, got {tol}")
        if centres.ndim != 2 or centres.shape[1] > MAX_DIM:
            raise ValueError(f"the grid backend serves d <= {MAX_DIM}, got centres {centres.shape}")
        if cells_per_radius < 1:
            raise ValueError(f"cells_per_radius must be >= 1, got {cells_per_radius}")
        lengthscale = _kernel_code(kernel)[0]
        self.kernel, self.tol = kernel, float(tol)
        self.n, self.d = centres.shape
        self.out_dim = coefficients.shape[1]
        total = coefficients.abs().sum(0, dtype=torch.float64).max().item() if self.n else 0.0
        #: the cutoff radius in lengthscales (inf: every centre is summed)
        self.radius = cutoff_radius(kernel, self.tol / total) if total > 0 else 0.0
        self.scale = lengthscale.to(centres).expand(self.d)  # z = c / scale
        z = centres / self.scale
        self.lo = z.min(0).values if self.n else z.new_zeros(self.d)
        extent = (z.max(0).values - self.lo).max().item() if self.n else 0.0
        # cells of side radius / cells_per_radius, but never more than ~4 N cells in all
        side = self.radius / cells_per_radius
        side = max(side, extent / max(1.0, (4.0 * max(self.n, 1)) ** (1 / self.d)), 1e-12)
        self.side = side if math.isfinite(side) else max(extent, 1.0)
        self.reach = (
            math.ceil(self.radius / self.side) if math.isfinite(self.radius) else None
        )  # None: every cell
        index = self._cells(z)
        self.shape = (index.max(0).values + 1).tolist() if self.n else [1] * self.d
        linear = self._linear(index)
        order = torch.argsort(linear, stable=True)
        self.centres, self.coefficients = centres[order], coefficients[order]
        counts = torch.bincount(linear, minlength=math.prod(self.shape))
        #: centres of cell l are self.centres[offsets[l] : offsets[l + 1]]
        self.offsets = torch.cat([counts.new_zeros(1), counts.cumsum(0)]).tolist()

    def _cells(self, z: Tensor) -> Tensor:
        return torch.floor((z - self.lo) / self.side).long()

    def _linear(self, index: Tensor) -> Tensor:
        out = torch.zeros_like(index[:, 0])
        for j in range(self.d):
            out = out * self.shape[j] + index[:, j]
        return out

    def __call__(self, queries: Tensor) -> Tensor:
        """f(queries) [M, d] -> [M, A], within ``tol`` of the exact sum per output."""
        m = queries.shape[0]
        out = queries.new_zeros(m, self.out_dim)
        if self.n == 0 or m == 0:
            return out
        if self.reach is None:
            return dense_kernel_sum(self.kernel, self.centres, self.coefficients, queries)
        index = self._cells(queries / self.scale.to(queries))
        cells, group = torch.unique(index, dim=0, return_inverse=True)
        order = torch.argsort(group, stable=True)
        bounds = torch.cat(
            [group.new_zeros(1), torch.bincount(group, minlength=len(cells)).cumsum(0)]
        ).tolist()
        for g, cell in enumerate(cells.tolist()):
            rows = order[bounds[g] : bounds[g + 1]]
            ranges = self._neighbourhood(cell)
            if not ranges:
                continue  # every centre is >= radius away
            idx = torch.cat([torch.arange(a, b) for a, b in ranges]).to(queries.device)
            out[rows] = dense_kernel_sum(
                self.kernel, self.centres[idx], self.coefficients[idx], queries[rows]
            )
        return out

    def _neighbourhood(self, cell: list[int]) -> list[tuple[int, int]]:
        """The [start, end) ranges of sorted centres in the cells within ``reach`` of ``cell``:
        one contiguous range per row of cells along the last axis."""
        k, shape = self.reach, self.shape
        assert k is not None  # a cutoff: __call__ sums densely otherwise
        spans = [(max(0, c - k), min(n - 1, c + k)) for c, n in zip(cell, shape, strict=True)]
        if any(lo > hi for lo, hi in spans):
            return []
        ranges = []
        (last_lo, last_hi), heads = spans[-1], spans[:-1]
        for head in itertools.product(*(range(lo, hi + 1) for lo, hi in heads)):
            row = 0
            for j, c in enumerate(head):
                row = row * shape[j] + c
            a = self.offsets[row * shape[-1] + last_lo]
            b = self.offsets[row * shape[-1] + last_hi + 1]
            if b > a:
                ranges.append((a, b))
        return ranges
