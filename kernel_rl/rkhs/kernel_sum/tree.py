"""Kernel sums by a kd-tree with cached node weights and a guaranteed error (paper §3.2).

The tree is built over the centres in scaled coordinates z = c / lengthscale, where a stationary
kernel is a non-increasing profile of the Euclidean distance. Each node caches its bounding box and
the sum of its coefficients (signed, per output) and of their absolute values. A query y descends
the tree; at a node whose box lies between distances r_min and r_max of y, every kernel value in
it lies in [k(r_max), k(r_min)], so replacing each by the midpoint k_mid errs by at most
(k(r_min) - k(r_max)) / 2 per unit of |coefficient|. The node's cached estimate
k_mid * sum(a_i) is taken when that error fits the remaining error budget: every node visited
brings atol * sum|a_i| of its own, and what earlier nodes left unused carries over (far nodes,
visited first, use almost none of theirs). Otherwise the query recurses, and sums a leaf exactly.
For every query and output j:

    |f_tree(y)_j - f(y)_j| <= atol * sum_i |a_ij|.

``atol = 0`` takes only nodes whose kernel values are all equal (in practice: exact sums).
Build O(N log N) (median splits on the widest dimension, by quickselect); queries run in
parallel over the CPU's cores (numba). Arithmetic is float64 and the output is rounded once to
the queries' dtype, so float32 inputs add at most eps_32 / 2 * |f(y)_j| <= eps_32 / 2 * s * sum_i
|a_ij| (s: the kernel's output scale), within ``kernel_sum.backends.rounding_error``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from kernel_rl.rkhs.kernels import Kernel

__all__ = ["KDTree", "PROFILES", "tree_supports"]

#: the radial profiles compiled into the tree (``Kernel.tree_terms`` names one), as profile codes
PROFILES = {"rbf": 0, "laplacian": 1, "matern15": 2, "matern25": 3}


def _kernel_code(kernel: Kernel) -> tuple[Tensor, int, float]:
    """(lengthscale, profile code, output scale), or ValueError."""
    terms = kernel.tree_terms()
    if terms is None or terms[1] not in PROFILES:
        raise ValueError(
            f"the tree backend needs a kernel with a compiled radial profile ({sorted(PROFILES)}, "
            f"or a scaling of one), got {type(kernel).__name__}"
        )
    return terms[0], PROFILES[terms[1]], terms[2]


def tree_supports(kernel: Kernel) -> bool:
    """Whether ``KDTree`` can sum this kernel."""
    terms = kernel.tree_terms()
    return terms is not None and terms[1] in PROFILES


@njit(cache=True, inline="always")
def _profile_sq(code, r2):
    if code == 0:
        return math.exp(-0.5 * r2)
    r = math.sqrt(r2)
    if code == 1:
        return math.exp(-r)
    if code == 2:
        s = math.sqrt(3.0) * r
        return (1.0 + s) * math.exp(-s)
    s = math.sqrt(5.0) * r
    return (1.0 + s + s * s / 3.0) * math.exp(-s)


@njit(cache=True)
def _select(perm, z, start, end, k, dim):
    """Reorder perm[start:end] so that perm[k] has the k-th smallest z[., dim] (quickselect)."""
    lo, hi = start, end - 1
    while lo < hi:
        mid = (lo + hi) // 2
        pivot = z[perm[mid], dim]
        i, j = lo, hi
        while i <= j:
            while z[perm[i], dim] < pivot:
                i += 1
            while z[perm[j], dim] > pivot:
                j -= 1
            if i <= j:
                perm[i], perm[j] = perm[j], perm[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return


@njit(cache=True)
def _build(z, a, leaf_size):
    n, d = z.shape
    out_dim = a.shape[1]
    leaves = 1  # median splits halve the size: at most this many leaves
    while leaves * leaf_size < n:
        leaves *= 2
    max_nodes = 2 * leaves
    perm = np.arange(n)
    start = np.zeros(max_nodes, np.int64)
    end = np.zeros(max_nodes, np.int64)
    left = -np.ones(max_nodes, np.int64)
    right = -np.ones(max_nodes, np.int64)
    lo = np.zeros((max_nodes, d))
    hi = np.zeros((max_nodes, d))
    wsum = np.zeros((max_nodes, out_dim))
    wabs = np.zeros((max_nodes, out_dim))
    stack = np.zeros(max_nodes, np.int64)
    count = 1
    start[0], end[0] = 0, n
    top = 1
    stack[0] = 0
    while top > 0:
        top -= 1
        node = stack[top]
        s, e = start[node], end[node]
        for j in range(d):
            lo[node, j] = np.inf
            hi[node, j] = -np.inf
        for p in range(s, e):
            i = perm[p]
            for j in range(d):
                v = z[i, j]
                if v < lo[node, j]:
                    lo[node, j] = v
                if v > hi[node, j]:
                    hi[node, j] = v
        if e - s <= leaf_size:
            for p in range(s, e):
                for c in range(out_dim):
                    wsum[node, c] += a[perm[p], c]
                    wabs[node, c] += abs(a[perm[p], c])
            continue
        dim, width = 0, -1.0
        for j in range(d):
            if hi[node, j] - lo[node, j] > width:
                dim, width = j, hi[node, j] - lo[node, j]
        if width <= 0.0:  # all points equal: a leaf, however many
            for p in range(s, e):
                for c in range(out_dim):
                    wsum[node, c] += a[perm[p], c]
                    wabs[node, c] += abs(a[perm[p], c])
            continue
        m = (s + e) // 2
        _select(perm, z, s, e, m, dim)
        for child, cs, ce in ((count, s, m), (count + 1, m, e)):
            start[child], end[child] = cs, ce
            stack[top] = child
            top += 1
        left[node], right[node] = count, count + 1
        count += 2
    # internal weights, children before parents (children have larger indices)
    for node in range(count - 1, -1, -1):
        if left[node] >= 0:
            for c in range(out_dim):
                wsum[node, c] = wsum[left[node], c] + wsum[right[node], c]
                wabs[node, c] = wabs[left[node], c] + wabs[right[node], c]
    n_ = count
    return perm, start[:n_], end[:n_], left[:n_], right[:n_], lo[:n_], hi[:n_], wsum[:n_], wabs[:n_]


@njit(cache=True, inline="always")
def _box_dist2(zq, q, lo, hi, node, d):
    """Squared distances from query q to the nearest and farthest points of a node's box."""
    dmin, dmax = 0.0, 0.0
    for j in range(d):
        x = zq[q, j]
        below, above = lo[node, j] - x, x - hi[node, j]
        g = below if below > 0.0 else (above if above > 0.0 else 0.0)
        dmin += g * g
        far = x - lo[node, j] if x - lo[node, j] > hi[node, j] - x else hi[node, j] - x
        dmax += far * far
    return dmin, dmax


@njit(cache=True, parallel=True, fastmath=True)
def _query(zq, z, a, start, end, left, right, lo, hi, wsum, wabs, code, outscale, atol, depth):
    """Depth-first, farther child first; z, a in tree order (a leaf's points contiguous).

    Every node visited is allotted atol * sum|a| of its points; an accepted node's error is at most
    (k_max - k_min) / 2 * sum|a|, exact leaves err by 0, and what a node does not use carries over
    (``slack``) to the nodes after it. The errors so never exceed atol * sum_i |a_i| in total.
    """
    m, d = zq.shape
    out_dim = a.shape[1]
    out = np.zeros((m, out_dim))
    tol = atol / outscale  # in units of the unscaled profile
    for q in prange(m):
        stack = np.empty(2 * depth + 2, np.int64)
        dists = np.empty((2 * depth + 2, 2))  # each stacked node's (d_min^2, d_max^2)
        slack = np.zeros(out_dim)
        top = 1
        stack[0] = 0
        dists[0, 0], dists[0, 1] = _box_dist2(zq, q, lo, hi, 0, d)
        while top > 0:
            top -= 1
            node = stack[top]
            dmin, dmax = dists[top, 0], dists[top, 1]
            kmax, kmin = _profile_sq(code, dmin), _profile_sq(code, dmax)
            half = 0.5 * (kmax - kmin)
            ok = True
            for c in range(out_dim):
                if half * wabs[node, c] > tol * wabs[node, c] + slack[c]:
                    ok = False
            if ok:
                mid = 0.5 * (kmax + kmin)
                for c in range(out_dim):
                    out[q, c] += mid * wsum[node, c]
                    slack[c] += (tol - half) * wabs[node, c]
            elif left[node] < 0:
                for p in range(start[node], end[node]):
                    r2 = 0.0
                    for j in range(d):
                        t = z[p, j] - zq[q, j]
                        r2 += t * t
                    k = _profile_sq(code, r2)
                    for c in range(out_dim):
                        out[q, c] += k * a[p, c]
                for c in range(out_dim):
                    slack[c] += tol * wabs[node, c]
            else:
                l, r = left[node], right[node]
                l0, l1 = _box_dist2(zq, q, lo, hi, l, d)
                r0, r1 = _box_dist2(zq, q, lo, hi, r, d)
                if l0 > r0:  # the farther child is pushed last, so popped first: far nodes
                    l, r, l0, l1, r0, r1 = r, l, r0, r1, l0, l1  # are cheap and leave slack
                stack[top], dists[top, 0], dists[top, 1] = l, l0, l1
                stack[top + 1], dists[top + 1, 0], dists[top + 1, 1] = r, r0, r1
                top += 2
        for c in range(out_dim):
            out[q, c] *= outscale
    return out


class KDTree:
    """A kd-tree over the terms of f = sum_i a_i k(c_i, .) that evaluates f within ``atol``.

    Args:
        kernel: a stationary kernel (or a positive scaling of one).
        centres: [N, d].
        coefficients: [N, A].
        leaf_size: most points in a leaf.
    """

    def __init__(self, kernel: Kernel, centres: Tensor, coefficients: Tensor, leaf_size: int = 32):
        lengthscale, self.code, self.outscale = _kernel_code(kernel)
        if leaf_size < 1:
            raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
        ls = lengthscale.detach().cpu().double().numpy()
        self.inv_lengthscale = 1.0 / ls
        self.z = np.ascontiguousarray(
            centres.detach().cpu().double().numpy() * self.inv_lengthscale
        )
        self.a = np.ascontiguousarray(coefficients.detach().cpu().double().numpy())
        self.n, self.out_dim = self.a.shape
        if self.n:
            perm, *nodes = _build(self.z, self.a, leaf_size)
            #: (start, end, left, right, lo, hi, wsum, wabs), in _query's argument order
            self.nodes = tuple(nodes)
            # points in tree order: a leaf's points are contiguous in memory
            self.z, self.a = np.ascontiguousarray(self.z[perm]), np.ascontiguousarray(self.a[perm])
            self.depth = int(math.ceil(math.log2(max(2, self.n / leaf_size)))) + 2
        self.leaf_size = leaf_size

    @property
    def num_nodes(self) -> int:
        return 0 if not self.n else len(self.nodes[0])

    def __call__(self, queries: Tensor, atol: float) -> Tensor:
        """f(queries) [M, d] -> [M, A], within atol * sum_i |a_i| per output."""
        if atol < 0 or not math.isfinite(atol):
            raise ValueError(f"atol must be finite and >= 0, got {atol}")
        m = queries.shape[0]
        if self.n == 0 or m == 0:
            return queries.new_zeros(m, self.out_dim)
        zq = np.ascontiguousarray(queries.detach().cpu().double().numpy() * self.inv_lengthscale)
        out = _query(  # type: ignore[call-arg]  # a numba dispatcher
            zq, self.z, self.a, *self.nodes, self.code, self.outscale, float(atol), self.depth + 64
        )
        return torch.from_numpy(out).to(device=queries.device, dtype=queries.dtype)
