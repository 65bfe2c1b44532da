"""The design of an update: Phi [N, B], Phi_tb = k(y_t, c_b), of N samples against a basis of B.

Every product an update needs is a product with Phi: a direction's Phi^T b (g at the basis) and
its Phi^T W Phi (the Fisher term), a critic's normal equations Phi^T Phi and Phi^T y, a
direction's values Phi alpha at the samples. One ``Design`` per iteration serves them all: the
critic's sweeps, the direction and the step read the same Phi, evaluated once.

Phi is held when it fits (``HOLD_BYTES``; 256 MiB in float32 at N = 102,400, B = 625), filled by
the first product; then each later product is one pass of matrix products. The Gram's products
(the O(N B^2) work) are float32, of factors floored so that no product is denormal (``safe32``:
on more than one CPU thread a denormal costs many normal products: docs/measurements.md), summed
over the blocks in float64; the O(N B) products Phi^T b and Phi alpha are float64. A design too
large to hold is streamed: each product evaluates its blocks again (in float64), at O(block)
memory, so an update never needs O(N B) memory, let alone O(N^2). The float32 Fisher-weighted
Gram's error against float64's is measured by ``benchmarks/update_cost.py`` (docs/measurements.md);
the tests hold it within 1e-5.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor

from kernel_rl.resources import physical_memory
from kernel_rl.rkhs.expansion import SumRule
from kernel_rl.rkhs.kernel_sum.dense import DEFAULT_BLOCK, no_denormals
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["Design", "FLOOR", "HOLD_BYTES", "safe32"]

#: the largest design held in memory, at most an eighth of the machine's
HOLD_BYTES = 2 * 2**30


#: values below this magnitude are 0 in float32 factors: a product of two factors is then 0 or
#: at least 2^-126, float32's smallest normal number, never a denormal
FLOOR = 2.0**-63


#: rows of a held Phi per block of ``normal``'s one pass (512 x 625 in float64: 2.4 MiB)
CACHED_ROWS = 512


def safe32(x: Tensor, nonnegative: bool = False) -> Tensor:
    """x in float32, with every |value| <= ``FLOOR`` set to 0 where denormals are not flushed;
    ``nonnegative``: x >= 0 is known (a nonnegative kernel's values), so one threshold of the
    cast gives the same values at fewer passes than the signed floor's abs and copysign.

    ``torch.set_flush_denormal`` (``no_denormals``) sets only the calling thread: on more CPU
    threads the others compute float32 products of tiny kernel values at denormal speed (the
    timings: docs/measurements.md, "Figures behind the code's choices"). On one CPU thread, and
    on CUDA, a plain cast (the floor's passes cost more than they save there). The floor moves
    a Gram entry by at most N 2^-63 |max factor|."""
    if x.device.type == "cuda" or torch.get_num_threads() == 1:
        return x.float()
    z = x.float()  # cast first: the floor's passes then read half the bytes; the same values
    if nonnegative:
        return torch.threshold_(z, FLOOR, 0.0)
    return torch.copysign(torch.threshold_(z.abs(), FLOOR, 0.0), z)


#: column blocks of a symmetric product (``add_symmetric``): 4 computes 5/8 of the full product
SYMMETRIC_PARTS = 4


def _edges(b: int) -> list[int]:
    return sorted({round(i * b / SYMMETRIC_PARTS) for i in range(SYMMETRIC_PARTS + 1)})


def add_symmetric(out: Tensor, left: Tensor, right: Tensor) -> None:
    """out [B, B] += left^T right [N, B] x [N, B] where that product is symmetric (right = W left
    for a diagonal W): only the blocks on and above the diagonal of ``SYMMETRIC_PARTS`` column
    blocks, ``mirror_`` then copies them below."""
    edges = _edges(out.shape[0])
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        out[lo:hi, lo:] += left[:, lo:hi].T @ right[:, lo:]


def mirror_(out: Tensor) -> Tensor:
    """The blocks below the diagonal of ``add_symmetric``'s column blocks, from those above."""
    edges = _edges(out.shape[0])
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        out[hi:, lo:hi] = out[lo:hi, hi:].T
    return out


def _hold_limit() -> int:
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
        products: the dtype of the Gram's block products and of a held Phi: float32 (of floored
            factors, ``safe32``) or float64.
    """

    def __init__(
        self,
        kernel: Kernel,
        samples: Tensor,
        basis: Tensor,
        hold: bool | None = None,
        block: int = DEFAULT_BLOCK,
        products: torch.dtype = torch.float32,
    ):
        if samples.ndim != 2 or basis.ndim != 2 or samples.shape[1] != basis.shape[1]:
            raise ValueError(
                f"samples [N, d] and basis [B, d] must share d, got {tuple(samples.shape)} "
                f"and {tuple(basis.shape)}"
            )
        self.kernel, self.samples, self.basis = kernel, samples.double(), basis.double()
        n, b = self.shape
        self.rows_per_block = max(1, block // max(b, 1))
        self.product_dtype = products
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

    @property
    def held(self) -> bool:
        """Whether Phi is kept in memory."""
        return self._phi is not None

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
                if self._phi is not None:
                    if self._phi.dtype == torch.float32:
                        phi = safe32(phi, self.kernel.nonnegative)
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
            sub._phi, sub._filled = self._whole()[index], sub.shape[0]
        return sub

    def _whole(self) -> Tensor:
        """The held Phi, filled."""
        assert self._phi is not None
        if self._filled < self.shape[0]:
            for _ in self.blocks():  # fill it
                pass
        return self._phi

    def _whole64(self) -> Tensor | None:
        """The held float64 Phi (a product is then one matrix product), else None."""
        return self._whole() if self._phi is not None and self._phi.dtype == torch.float64 else None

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
        if (whole := self._whole64()) is not None:
            return whole.T @ b
        out = torch.zeros(self.shape[1], b.shape[1], dtype=torch.float64, device=b.device)
        for rows, phi in self.blocks():
            out += phi.double().T @ b[rows]
        return out

    def apply(self, alpha: Tensor, sums: SumRule | None = None) -> Tensor:
        """Phi alpha [N, A] (float64) for alpha [B, A]: sum_b alpha_b k(c_b, y_t) at the samples
        (a design that is not held: as ``sums`` says, where given)."""
        if sums is not None and not self.held:
            return sums(self.kernel, self.basis, alpha, self.samples, DEFAULT_BLOCK)
        a = alpha.double()
        if (whole := self._whole64()) is not None:
            return whole @ a
        out = torch.empty(self.shape[0], a.shape[1], dtype=torch.float64, device=a.device)
        for rows, phi in self.blocks():
            out[rows] = phi.double() @ a
        return out

    def normal(self, alpha: Tensor) -> tuple[Tensor, Tensor]:
        """(Phi^T Phi alpha [B, A], Phi alpha [N, A]) in float64 (exact products of the held
        entries), in one pass over the rows: a held Phi in blocks that stay in cache (a float32
        Phi read as float64 block by block costs less than two float64 passes:
        docs/measurements.md)."""
        a = alpha.double()
        if self._phi is None:
            fitted = self.apply(a)
            return self.cross(fitted), fitted
        phi = self._whole()
        out = torch.zeros(self.shape[1], a.shape[1], dtype=torch.float64, device=a.device)
        fitted = torch.empty(self.shape[0], a.shape[1], dtype=torch.float64, device=a.device)
        for s in range(0, self.shape[0], CACHED_ROWS):
            block = phi[s : s + CACHED_ROWS].double()
            out.addmm_(block.T, torch.mm(block, a, out=fitted[s : s + CACHED_ROWS]))
        return out, fitted

    def gram(self, weights: Tensor | None = None, products: torch.dtype | None = None) -> Tensor:
        """sum_t Phi_tb W_t[a, a'] Phi_tb' [B, A, B, A] (float64) for weight matrices W [N, A, A],
        or [N] (the same weight on every output: [B, 1, B, 1]), or None (unit weights: Phi^T
        Phi, [B, 1, B, 1]); the block products in ``products`` (None: the design's dtype;
        float32: of factors floored by ``safe32``), summed in float64."""
        return self.moments(None, weights, products)[1]

    def moments(
        self,
        coefficients: Tensor | None,
        weights: Tensor | None = None,
        products: torch.dtype | None = None,
    ) -> tuple[Tensor | None, Tensor]:
        """(Phi^T b [B, A] or None without coefficients, ``gram(weights)``) in one pass over the
        rows: a streamed design evaluates its kernel once for both. ``products``: this call's
        dtype of the Gram's products (None: the design's), e.g. float64 for a system whose
        condition the Gram squares with little regularisation."""
        w = None if weights is None else weights.double()
        if w is not None and w.ndim == 3 and w.shape[1:] == (1, 1):
            w = w[:, 0, 0]  # one output: scalar weights (the square-root product where >= 0)
        a = 1 if w is None or w.ndim == 1 else w.shape[1]
        nb = self.shape[1]
        device = self.samples.device
        gram = torch.zeros(nb, a, nb, a, dtype=torch.float64, device=device)
        b = None if coefficients is None else coefficients.double()
        cross = (
            None if b is None else torch.zeros(nb, b.shape[1], dtype=torch.float64, device=device)
        )
        fast = (products or self.product_dtype) == torch.float32
        nonnegative = self.kernel.nonnegative
        for rows, phi in self.blocks():
            phi64 = phi.double()
            if cross is not None and b is not None:
                cross += phi64.T @ b[rows]
            left = phi64
            if fast:
                left = phi if phi.dtype == torch.float32 else safe32(phi64, nonnegative)
            if w is None:
                add_symmetric(gram[:, 0, :, 0], left, left)
                continue
            wr = w[rows]
            if w.ndim == 1 and fast and bool((wr >= 0).all()):
                # Phi^T W Phi = (W^1/2 Phi)^T (W^1/2 Phi), the product in float32 (of a floored
                # Phi) where Phi is held so
                root = wr.sqrt()[:, None]
                u = root.float() * phi if phi.dtype == torch.float32 else root * phi64
                u = safe32(u, nonnegative)
                add_symmetric(gram[:, 0, :, 0], u, u)
                continue
            if w.ndim == 1:
                right = wr[:, None] * phi64
                add_symmetric(gram[:, 0, :, 0], left, safe32(right) if fast else right)
                continue
            for i in range(a):
                for j in range(a):
                    right = wr[:, i, j, None] * phi64
                    gram[:, i, :, j] += left.T @ (safe32(right) if fast else right)
        if a == 1:
            mirror_(gram[:, 0, :, 0])
        return cross, gram
