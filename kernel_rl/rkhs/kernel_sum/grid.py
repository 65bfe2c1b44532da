"""Kernel sums with a cutoff on a grid of cells: every term near a query exactly, none far (d <= 3).

A stationary kernel's value falls below any eps beyond some radius r(eps). The sum at absolute
tolerance ``tol`` keeps, for each query y, exactly the terms with k(c_i, y) > tau = tol /
max_j sum_i |a_ij| (those within r(tau) of y) and leaves out the others, each of which is below
tau |a_i|. For every query and output j:

    |f_grid(y)_j - f(y)_j| <= tau * sum_{i left out} |a_ij| <= tau * sum_i |a_ij| <= tol

(``tol = 0`` takes every centre: the dense sum). To find them, the centres are sorted into cubic
cells of side s (in scaled coordinates z = c / lengthscale) and the queries grouped into tiles of
t x t (x t) cells; each tile sums the centres of the cells within reach = ceil(r / s) cells of it
by dense blocks of the Gram matrix, masked at tau. The tile's side t is chosen per call from the
cell counts (``TILE_CALL`` below): few queries per tile cost a call each, large tiles sum centres
beyond the radius that the mask then drops. ``at(tol)`` re-cuts the same cells at another
tolerance, and ``partial_sums`` gives the sums at a whole ladder of tolerances in one pass (what
``kernel_sum.accuracy`` checks against the exact sum at its probes).

The near terms are computed by the dense backend's Gram blocks in the centres' dtype (CPU or
CUDA), so on top of ``tol`` they carry that dtype's rounding, ``kernel_sum.backends.rounding_error``:
negligible in float64, in float32 up to eps_32 (N + 4 (d + 4) (1 + R^2)) s sum_i |a_ij| (R: the
largest scaled norm of a centre or query, s: the kernel's output scale); a ``tol`` below that floor
buys nothing. The work is the number of (query, centre) pairs within about r, against N * M for
dense.
"""

from __future__ import annotations

import copy
import itertools
import math

import torch
from torch import Tensor

from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, dense_kernel_sum
from kernel_rl.rkhs.kernel_sum.tree import _kernel_code, _profile_sq
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["GridSum", "cutoff_radius"]

#: the largest dimension the grid serves: the neighbourhood of a cell has (2k + 1)^d cells
MAX_DIM = 3
#: what one tile's call costs beyond its kernel evaluations, in kernel evaluations: per call (the
#: set-up of its blocks, the scatter of its rows) and per centre it gathers (the gather, scaling
#: and augmenting of its rows); ``python -m benchmarks.kernel_sum --accuracy`` measures both
TILE_CALL = 90_000
TILE_CENTRE = 9
#: the largest tile side tried, in cells
MAX_TILE = 8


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


def _check_tol(tol: float) -> None:
    if not (tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be finite and >= 0, got {tol}")


class GridSum:
    """f = sum_i a_i k(c_i, .) on a grid of cells: at each query, exactly the terms with
    k(c_i, y) > tol / max_j sum_i |a_ij|, so within ``tol`` of f for every query and output (see
    the module's docstring).

    Args:
        kernel: a stationary kernel (or a positive scaling of one), with a radial profile the
            tree backend knows (RBF, Laplacian, Matern 3/2, 5/2).
        centres: [N, d], d <= 3.
        coefficients: [N, A].
        tol: the absolute error allowed in f, >= 0 (0: exact), on top of the dtype's rounding.
        cells_per_radius: cells across the cutoff radius (2: a one-cell tile sums a block of
            5^d cells, about 2.5x (d = 2) the cutoff disc's area; more: finer cells, so ``at`` a
            looser tolerance still cuts close to its smaller radius).
    """

    def __init__(
        self,
        kernel: Kernel,
        centres: Tensor,
        coefficients: Tensor,
        tol: float,
        cells_per_radius: int = 2,
    ):
        if centres.ndim != 2 or centres.shape[1] > MAX_DIM:
            raise ValueError(f"the grid backend serves d <= {MAX_DIM}, got centres {centres.shape}")
        if cells_per_radius < 1:
            raise ValueError(f"cells_per_radius must be >= 1, got {cells_per_radius}")
        _check_tol(tol)
        self.kernel = kernel
        self.n, self.d = centres.shape
        self.out_dim = coefficients.shape[1]
        self.total = coefficients.abs().sum(0, dtype=torch.float64).max().item() if self.n else 0.0
        self.scale = _kernel_code(kernel)[0].to(centres).expand(self.d)  # z = c / scale
        z = centres / self.scale
        self.lo = z.min(0).values if self.n else z.new_zeros(self.d)
        extent = (z.max(0).values - self.lo).max().item() if self.n else 0.0
        # cells of side radius / cells_per_radius, but never more than ~4 N cells in all
        side = self._radius(tol) / cells_per_radius
        side = max(side, extent / max(1.0, (4.0 * max(self.n, 1)) ** (1 / self.d)), 1e-12)
        self.side = side if math.isfinite(side) else max(extent, 1.0)
        self._cut(tol)
        index = self._cells(z)
        self.shape = (index.max(0).values + 1).tolist() if self.n else [1] * self.d
        linear = self._linear(index)
        order = torch.argsort(linear, stable=True)
        # the sorted terms side by side, so that a block takes one gather
        self._terms = torch.cat([centres, coefficients.to(centres.dtype)], 1)[order]
        self.centres, self.coefficients = self._terms[:, : self.d], self._terms[:, self.d :]
        counts = torch.bincount(linear, minlength=math.prod(self.shape))
        #: centres of cell l are self.centres[offsets[l] : offsets[l + 1]]
        self.offsets = torch.cat([counts.new_zeros(1), counts.cumsum(0)]).tolist()
        # the centres in any box of cells by inclusion-exclusion: prefix sums with a zero border
        prefix = torch.nn.functional.pad(counts.view(self.shape).cpu(), [1, 0] * self.d)
        for j in range(self.d):
            prefix = prefix.cumsum(j)
        self._prefix = prefix

    def _radius(self, tol: float) -> float:
        """The cutoff radius of ``tol`` in lengthscales (inf for 0: every centre)."""
        return cutoff_radius(self.kernel, tol / self.total) if self.total > 0 else 0.0

    def _cut(self, tol: float) -> None:
        """Set the tolerance, its kernel threshold, its radius and its reach in cells."""
        self.tol = float(tol)
        #: the kernel value below which a term is left out (0: none is)
        self.threshold = self.tol / self.total if self.total > 0 else 0.0
        #: the cutoff radius in lengthscales (inf: every centre is summed)
        self.radius = self._radius(self.tol)
        #: cells within reach of a query's cell (None: every cell)
        self.reach = math.ceil(self.radius / self.side) if math.isfinite(self.radius) else None

    def at(self, tol: float) -> GridSum:
        """The same cells cut at another tolerance (a shallow copy: the sorted centres are
        shared)."""
        _check_tol(tol)
        other = copy.copy(self)
        other._cut(tol)
        return other

    def _cells(self, z: Tensor) -> Tensor:
        return torch.floor((z - self.lo) / self.side).long()

    def _linear(self, index: Tensor) -> Tensor:
        out = torch.zeros_like(index[:, 0])
        for j in range(self.d):
            out = out * self.shape[j] + index[:, j]
        return out

    def __call__(self, queries: Tensor) -> Tensor:
        """f(queries) [M, d] -> [M, A], within ``tol`` of the exact sum per output."""
        out = queries.new_zeros(queries.shape[0], self.out_dim)
        if self.n == 0 or queries.shape[0] == 0:
            return out
        if self.reach is None:
            return dense_kernel_sum(self.kernel, self.centres, self.coefficients, queries)
        cells = self._cells(queries / self.scale.to(queries))
        for rows, idx in self._tiles(cells, self._tile(cells)):
            c, w = self._gather(idx)
            out[rows] = dense_kernel_sum(self.kernel, c, w, queries[rows], threshold=self.threshold)
        return out

    def _gather(self, idx: Tensor) -> tuple[Tensor, Tensor]:
        """The sorted centres [n, d] and coefficients [n, A] at idx, by one gather."""
        terms = self._terms.index_select(0, idx)
        return terms[:, : self.d], terms[:, self.d :]

    def partial_sums(self, queries: Tensor, tols: list[float]) -> Tensor:
        """The sums at each of ``tols`` (decreasing, none below this grid's ``tol``, > 0) at the
        queries [M, d] in one pass: [K, M, A], row k what ``at(tols[k])(queries)`` gives (up to
        the rounding of the Gram blocks' shapes)."""
        k, m, a = len(tols), queries.shape[0], self.out_dim
        thresholds = torch.tensor(tols, dtype=torch.float64) / max(self.total, 1e-300)
        if k and not (bool((thresholds.diff() < 0).all()) and tols[-1] >= self.tol > 0):
            raise ValueError(f"tols must decrease and stay >= this grid's tol {self.tol}: {tols}")
        out = queries.new_zeros(m, k + 1, a)
        if self.n and m and k:
            ascending = thresholds.flip(0).to(queries)
            for tile, idx in self._tiles(self._cells(queries / self.scale.to(queries)), 1):
                c, w = self._gather(idx)
                step = max(1, DEFAULT_BLOCK // len(idx))
                for rows in tile.split(step):
                    g = self.kernel.gram(queries[rows], c)  # [q, n]
                    # bin b: the terms kept (k(c, y) > threshold) from rung b on (b = k: at none)
                    bins = k - torch.searchsorted(ascending, g)
                    flat = bins + (k + 1) * torch.arange(len(rows), device=g.device)[:, None]
                    acc = out.new_zeros(len(rows) * (k + 1), a)
                    acc.index_add_(0, flat.reshape(-1), (g[:, :, None] * w[None]).reshape(-1, a))
                    out[rows] = acc.view(len(rows), k + 1, a)
        return out[:, :k].cumsum(1).transpose(0, 1)

    def _tile(self, index: Tensor) -> int:
        """The tile side t (cells) in 1..MAX_TILE that minimises the modelled cost of a call on
        queries in the cells ``index`` [M, d]: per occupied tile, ``TILE_CALL`` plus the centres
        within reach of it times (``TILE_CENTRE`` + its queries), in kernel evaluations."""
        assert self.reach is not None
        cells, per_cell = torch.unique(index.cpu(), dim=0, return_counts=True)
        best, best_cost = 1, math.inf
        for t in range(1, MAX_TILE + 1):
            tiles, inverse = torch.unique(torch.div(cells, t, rounding_mode="floor"), dim=0,
                                          return_inverse=True)  # fmt: skip
            per_tile = torch.bincount(inverse, weights=per_cell.double(), minlength=len(tiles))
            block = self._box(tiles * t, t).double()
            cost = len(tiles) * TILE_CALL + float((block * (TILE_CENTRE + per_tile)).sum())
            if cost < best_cost:
                best, best_cost = t, cost
        return best

    def _box(self, corner: Tensor, t: int) -> Tensor:
        """The centres in the cells within reach of each tile [T, d] (its lowest cell, t cells
        wide): [T], by inclusion-exclusion over the prefix sums."""
        assert self.reach is not None
        hi_cap = torch.tensor(self.shape)
        lo = (corner - self.reach).clamp(0, None).minimum(hi_cap)
        hi = (corner + t + self.reach).clamp(0, None).minimum(hi_cap)  # exclusive
        total = torch.zeros(len(corner), dtype=torch.long)
        for bits in itertools.product((0, 1), repeat=self.d):
            at = torch.where(torch.tensor(bits, dtype=torch.bool), hi, lo)
            sign = (-1) ** (self.d - sum(bits))
            total += sign * self._prefix[tuple(at.unbind(1))]
        return total

    def _tiles(self, index: Tensor, t: int):
        """(rows of the queries, indices of the sorted centres within ``reach`` cells) per
        occupied tile of t cells a side, for the queries' cells ``index`` [M, d]."""
        tiles, group = torch.unique(torch.div(index, t, rounding_mode="floor"), dim=0,
                                    return_inverse=True)  # fmt: skip
        order = torch.argsort(group, stable=True)
        bounds = torch.cat(
            [group.new_zeros(1), torch.bincount(group, minlength=len(tiles)).cumsum(0)]
        ).tolist()
        for g, tile in enumerate((tiles * t).tolist()):
            ranges = self._neighbourhood(tile, t)
            if ranges:  # else every centre is beyond the radius
                idx = torch.cat([torch.arange(a, b) for a, b in ranges]).to(index.device)
                yield order[bounds[g] : bounds[g + 1]], idx

    def _neighbourhood(self, corner: list[int], t: int) -> list[tuple[int, int]]:
        """The [start, end) ranges of sorted centres in the cells within ``reach`` of the tile
        at ``corner`` (t cells wide): one contiguous range per row of cells along the last axis."""
        reach, shape = self.reach, self.shape
        assert reach is not None  # a cutoff: __call__ sums densely otherwise
        spans = [(max(0, c - reach), min(n - 1, c + t - 1 + reach))
                 for c, n in zip(corner, shape, strict=True)]  # fmt: skip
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
