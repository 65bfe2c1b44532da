"""Exact kernel sums by blocks of the Gram matrix (CPU and CUDA): the reference backend."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor

from kernel_rl.rkhs.kernels import Kernel

#: default number of Gram entries held at once (2^20 float32 entries = 4 MiB per block).
DEFAULT_BLOCK = 1 << 20


@contextmanager
def no_denormals() -> Iterator[None]:
    """Flush denormal floats to zero inside the block (restored after).

    Products of tiny kernel values (e.g. exp(-80) times a small coefficient or weight) are
    denormal floats, on which x86 arithmetic is many times slower: a denormal contributes less than
    1e-37 (float32) to a sum, so flushing it changes no result that matters.
    """
    previous = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if previous:  # supported: restore the default (off)
            torch.set_flush_denormal(False)


def dense_kernel_sum(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    queries: Tensor,
    block: int = DEFAULT_BLOCK,
    threshold: float = 0.0,
) -> Tensor:
    """sum_i coefficients[i] * k(centres[i], queries[j]) for every query, over the terms with
    k(centres[i], queries[j]) > ``threshold`` (0: every term).

    Args:
        kernel: the kernel k.
        centres: [N, d].
        coefficients: [N, A].
        queries: [M, d], same dtype and device as ``centres``.
        block: at most this many Gram entries are materialised at a time, so memory is
            O(block + M * A) whatever N * M is.
        threshold: kernel values at or below it are left out (the cutoff grid's terms beyond
            its radius).

    Returns:
        [M, A].
    """
    n, m = centres.shape[0], queries.shape[0]
    out = queries.new_zeros(m, coefficients.shape[1])
    if n == 0 or m == 0:
        return out
    qb = min(m, 2048, block)  # wide query blocks, so the centre loop streams over memory
    nb = max(1, block // qb)
    with no_denormals():
        for q0 in range(0, m, qb):
            q = queries[q0 : q0 + qb]
            acc = out[q0 : q0 + qb]
            for c0 in range(0, n, nb):
                k = kernel.gram(q, centres[c0 : c0 + nb])
                if threshold > 0:
                    torch.threshold_(k, threshold, 0.0)
                acc.addmm_(k, coefficients[c0 : c0 + nb])
    return out


def inner_product(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    other_centres: Tensor,
    other_coefficients: Tensor,
    block: int = DEFAULT_BLOCK,
) -> Tensor:
    """<f, g>_H = sum_ij a_i . b_j k(c_i, c'_j), exactly, for f = (centres, coefficients) and
    g = (other_centres, other_coefficients); a scalar tensor."""
    values = dense_kernel_sum(kernel, centres, coefficients, other_centres, block)
    return (values * other_coefficients).sum()
