"""The design of an update: Phi [N, B], Phi_tb = k(y_t, c_b), of N samples against a basis of B.

Every product an update needs is a product with Phi: a direction's Phi^T b (g at the basis) and
its Phi^T W Phi (the Fisher term), a critic's normal equations Phi^T Phi and Phi^T y, a
direction's values Phi alpha at the samples. One ``Design`` per iteration serves them all: the
critic's sweeps, the direction and the step read the same Phi, evaluated once.

Phi is held when it fits (``HOLD_BYTES``; 256 MiB in float32 at N = 102,400, B = 625), filled by
the first product; then each later product is one pass of matrix products. Products and the held
Phi are float32 where that is fast (``product_dtype``: CUDA, one CPU thread), else float64, the
products of each block of rows summed over the blocks in float64. A design too large to hold is streamed: each product evaluates its blocks again (in
float64), at O(block) memory, so an update never needs O(N B) memory, let alone O(N^2). The
float32 Gram is within about 1e-6 of float64's, relative.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor

from kernel_rl.rkhs.expansion import SumRule
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, no_denormals
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["Design", "HOLD_BYTES", "product_dtype"]

#: the largest design held in memory, at most an eighth of the machine's
HOLD_BYTES = 2 * 2**30


def product_dtype(device: torch.device) -> torch.dtype:
    """float32 where its products are fast: on CUDA, and on one CPU thread, whose denormals
    ``no_denormals`` flushes. ``torch.set_flush_denormal`` sets only the calling thread: on more
    CPU threads the others compute float32 products of tiny kernel values at denormal speed (a
    float32 X^T X of 20,000 x 600 such values: 0.10 s on one flushed thread, 0.54 s on two,
    against 0.07 s for normal values), so there the products are float64, whose range no kernel
    value leaves."""
    if device.type == "cuda" or torch.get_num_threads() == 1:
        return torch.float32
    return torch.float64


def _hold_limit() -> int:
    from kernel_rl.run.resources import physical_memory

    return min(HOLD_BYTES, physical_memory() // 8)


class Design:
    """Phi = k(samples, basis) for samples [N, d] and basis [B, d] (both kept in float64).

    Args:
        kernel: k.
        samples: y_t [N, d].
        basis: c_b [B, d].
        hold: keep Phi in memory (in ``products``' dtype); None: when it takes at most
            ``HOLD_BYTES`` (and an eighth of the physical memory).
        block: entries of Phi per streamed block.
        products: the dtype of the block products (None: ``product_dtype`` of the device).
    """

    def __init__(
        self,
        kernel: Kernel,
        samples: Tensor,
        basis: Tensor,
        hold: bool | None = None,
        block: int = DEFAULT_BLOCK,
        products: torch.dtype | None = None,
    ):
        if samples.ndim != 2 or basis.ndim != 2 or samples.shape[1] != basis.shape[1]:
            raise ValueError(
                f"samples [N, d] and basis [B, d] must share d, got {tuple(samples.shape)} "
                f"and {tuple(basis.shape)}"
            )
        self.kernel, self.samples, self.basis = kernel, samples.double(), basis.double()
        n, b = self.shape
        self.rows_per_block = max(1, block // max(b, 1))
        #: the dtype of the products (and of a held Phi): float32 where denormals are flushed on
        #: every thread that computes them (CUDA; a single CPU thread), else float64
        self.product_dtype = products or product_dtype(self.samples.device)
        if self.product_dtype not in (torch.float32, torch.float64):
            raise ValueError(f"products must be torch.float32 or float64, got {products}")
        size = torch.empty((), dtype=self.product_dtype).element_size()
        if hold is None:
            hold = n * b * size <= _hold_limit()
        #: Phi, filled by the first pass over the rows (None: not held)
        self._phi: Tensor | None = None
        if hold:
            self._phi = torch.empty(n, b, dtype=self.product_dtype, device=self.samples.device)
        self._filled = 0  # rows of the held Phi evaluated so far
        self.held = hold

    @property
    def shape(self) -> tuple[int, int]:
        """(N, B)."""
        return self.samples.shape[0], self.basis.shape[0]

    def blocks(self) -> Iterator[tuple[slice, Tensor]]:
        """(rows, Phi[rows]) over the samples, with denormals flushed: views of the held Phi, else
        float64 blocks evaluated now (a held Phi is filled by its first pass)."""
        n, step = self.shape[0], self.rows_per_block
        with no_denormals():
            for s in range(0, n, step):
                rows = slice(s, min(s + step, n))
                if self._phi is not None and rows.stop <= self._filled:
                    yield rows, self._phi[rows]
                    continue
                phi = self.kernel.gram(self.samples[rows], self.basis)
                if self._phi is not None:  # (converted with denormals flushed: tiny values: 0)
                    self._phi[rows] = phi
                    self._filled = rows.stop
                    phi = self._phi[rows]
                yield rows, phi

    def rows(self, index: Tensor) -> Design:
        """The design of the samples ``index`` (the rows of a held Phi are copied)."""
        sub = Design(
            self.kernel, self.samples[index], self.basis, hold=False, products=self.product_dtype
        )
        if self._phi is not None:
            for _ in self.blocks():  # fill it
                pass
            sub._phi, sub._filled, sub.held = self._phi[index], sub.shape[0], True
        return sub

    def matches(self, kernel: Kernel, samples: Tensor) -> bool:
        """Whether this is the design of ``kernel`` at ``samples`` (to float32 rounding)."""
        return (
            type(kernel) is type(self.kernel)
            and kernel.config() == self.kernel.config()
            and samples.shape == self.samples.shape
            and torch.allclose(samples.double(), self.samples, rtol=1e-6, atol=1e-6)
        )

    # ------------------------------------------------------------------ products
    def cross(self, coefficients: Tensor, sums: SumRule | None = None) -> Tensor:
        """Phi^T b [B, A] (float64) for b [N, A]: g(c_b) for g = sum_t b_t k(y_t, .). A design
        that is not held runs it as the kernel sum ``sums`` says, where given."""
        if sums is not None and not self.held:
            return sums(self.kernel, self.samples, coefficients, self.basis, DEFAULT_BLOCK)
        b = coefficients.double()
        out = torch.zeros(self.shape[1], b.shape[1], dtype=torch.float64, device=b.device)
        for rows, phi in self.blocks():
            phi = phi.to(self.product_dtype)
            out += (phi.T @ b[rows].to(phi.dtype)).double()
        return out

    def apply(self, alpha: Tensor, sums: SumRule | None = None) -> Tensor:
        """Phi alpha [N, A] (float64) for alpha [B, A]: sum_b alpha_b k(c_b, y_t) at the samples
        (a design that is not held: as ``sums`` says, where given)."""
        if sums is not None and not self.held:
            return sums(self.kernel, self.basis, alpha, self.samples, DEFAULT_BLOCK)
        a = alpha.double()
        out = torch.empty(self.shape[0], a.shape[1], dtype=torch.float64, device=a.device)
        for rows, phi in self.blocks():
            phi = phi.to(self.product_dtype)
            out[rows] = (phi @ a.to(phi.dtype)).double()
        return out

    def gram(self, weights: Tensor | None = None) -> Tensor:
        """sum_t Phi_tb W_t[a, a'] Phi_tb' [B, A, B, A] (float64) for weight matrices W [N, A, A],
        or [N] (the same weight on every output: [B, 1, B, 1]), or None (unit weights: Phi^T
        Phi, [B, 1, B, 1]); the block products in ``product_dtype``, summed in float64."""
        return self.moments(None, weights)[1]

    def moments(
        self, coefficients: Tensor | None, weights: Tensor | None = None
    ) -> tuple[Tensor | None, Tensor]:
        """(Phi^T b [B, A] or None without coefficients, ``gram(weights)``) in one pass over the
        rows: a streamed design evaluates its kernel once for both."""
        w = None if weights is None else weights.double()
        a = 1 if w is None or w.ndim == 1 else w.shape[1]
        nb = self.shape[1]
        device = self.samples.device
        gram = torch.zeros(nb, a, nb, a, dtype=torch.float64, device=device)
        b = None if coefficients is None else coefficients.double()
        cross = (
            None if b is None else torch.zeros(nb, b.shape[1], dtype=torch.float64, device=device)
        )
        for rows, phi in self.blocks():
            phi = phi.to(self.product_dtype)
            if cross is not None and b is not None:
                cross += (phi.T @ b[rows].to(phi.dtype)).double()
            if w is None:
                gram[:, 0, :, 0] += phi.T @ phi
                continue
            wr = w[rows].to(phi.dtype)
            if w.ndim == 1:
                gram[:, 0, :, 0] += phi.T @ (wr[:, None] * phi)
                continue
            for i in range(a):
                for j in range(a):
                    gram[:, i, :, j] += phi.T @ (wr[:, i, j, None] * phi)
        return cross, gram
