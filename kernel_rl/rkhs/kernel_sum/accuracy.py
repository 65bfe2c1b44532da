"""Kernel sums that meet an accuracy: the relative RMS error asked for, on the data at hand.

The grid's and the tree's tolerances bound the worst case of each query (k(r) times sum_i |a_i|),
which for signed, cancelling coefficients lies far above the achieved error, by a factor that
depends on the data: a user cannot know which ``tol`` gives a relative RMS error of 1e-3.
``tolerance_for`` finds one from the data:

1. the exact (dense) sum at ``probes`` queries drawn from the queries gives f's RMS; for a
   ladder of cutoff radii (where the kernel falls 4x per rung), the error of leaving out the
   centres beyond each radius is estimated at the probes from ``ESTIMATE_CENTRES`` of the
   centres (each probe's terms bucketed by distance, rescaled);
2. from ``LOOSER`` rungs above the loosest tolerance whose estimated error is within
   ``rtol / SAFETY`` (the estimate leaves out every centre beyond the radius, where a sum keeps
   whole cells: it is conservative), each tolerance is built and checked on the probes, rung by
   rung, until the probes' error is within ``rtol / SAFETY`` (the margin covers the probes'
   estimate of the other queries' error).

The ladder ends at the bound's own tolerance, ``rtol * RMS(f)``, which every query meets without
an estimate (each is within it). Errors are relative to the probes' RMS of f, an estimate of the
queries' RMS; with at most ``probes`` queries the probes are all of them, so the check is exact.
The rounding of the inputs' dtype comes on top, as in ``kernel_rl.rkhs.kernel_sum.backends``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum
from kernel_rl.rkhs.kernel_sum.grid import cutoff_radius
from kernel_rl.rkhs.kernel_sum.tree import _kernel_code
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["PROBES", "SAFETY", "Accuracy", "tolerance_for"]

#: queries the exact sum is computed at (an RMS estimated to about 1 / sqrt(2 PROBES))
PROBES = 64
#: the probes' error must be this far inside rtol (their estimate of the other queries' error)
SAFETY = 2.0
#: centres the left-out terms are estimated from (a uniform sample, rescaled)
ESTIMATE_CENTRES = 50_000
#: rungs above the estimate's choice that the probes also try (the estimate is conservative)
LOOSER = 2
#: rungs of the ladder: k(r) = 4^-1 .. 4^-RUNGS of the kernel's scale (down to ~1e-18)
RUNGS = 30


@dataclass(frozen=True)
class Accuracy:
    """A tolerance that meets a relative RMS error.

    Attributes:
        tol: the absolute tolerance to build the sum with (0: exact).
        error: the relative RMS error it achieved on the probes (0 for an exact sum).
        bound_tol: the bound's tolerance, rtol * RMS(f) (``tol`` is at least this).
        probes: how many queries were probed.
        built: the sum built at ``tol`` (None: ``tol`` is 0, sum exactly).
    """

    tol: float
    error: float
    bound_tol: float
    probes: int
    built: Callable[[Tensor], Tensor] | None = None


def _rms(x: Tensor) -> float:
    return float(x.double().pow(2).mean().sqrt()) if x.numel() else 0.0


@torch.no_grad()
def tolerance_for(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    queries: Tensor,
    rtol: float,
    build: Callable[[float], Callable[[Tensor], Tensor]],
    probes: int = PROBES,
    generator: torch.Generator | None = None,
) -> Accuracy:
    """The loosest tolerance (of the ladder in the module docstring) at which ``build(tol)``, a
    sum ``queries [P, d] -> [P, A]``, meets a relative RMS error ``rtol`` on the probes.

    Args:
        kernel: a stationary kernel the approximate backends serve.
        centres: [N, d]; coefficients: [N, A]; queries: [M, d].
        rtol: the relative RMS error asked for, > 0.
        build: ``tol -> sum``, the backend built at an absolute tolerance.
        probes: how many queries the exact sum is computed at.
        generator: the probes' draw (default: a fixed seed, so the choice is reproducible).
    """
    if not (rtol > 0 and math.isfinite(rtol)):
        raise ValueError(f"rtol must be finite and > 0, got {rtol}")
    m = queries.shape[0]
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    pick = torch.randperm(m, generator=gen)[: min(probes, m)].to(queries.device)
    q = queries[pick]
    total = float(coefficients.abs().sum(0, dtype=torch.float64).max()) if centres.numel() else 0.0
    if total == 0 or q.shape[0] == 0:
        return Accuracy(0.0, 0.0, 0.0, int(q.shape[0]))
    lengthscale, _, outscale = _kernel_code(kernel)
    lengthscale = lengthscale.to(centres.dtype).expand(centres.shape[1])
    # the ladder: tolerances total * k(r) for radii where k falls 4x per rung (loosest first)
    tols = [total * outscale * 4.0**-j for j in range(1, RUNGS + 1)]
    radii = [cutoff_radius(kernel, t / total) for t in tols]
    exact = dense_kernel_sum(kernel, centres, coefficients, q).double()
    rms = _rms(exact)
    if rms == 0:
        return Accuracy(0.0, 0.0, 0.0, int(q.shape[0]))
    # the left-out terms from a uniform sample of the centres, rescaled (they steer the ladder
    # only: the probes' check decides)
    n = centres.shape[0]
    sample = torch.randperm(n, generator=gen)[:ESTIMATE_CENTRES].to(centres.device)
    beyond = _beyond(kernel, centres[sample], coefficients[sample], q, lengthscale, radii)
    beyond *= n / sample.numel()
    bound_tol = rtol * rms
    # the loosest rung whose left-out terms are well within rtol, and every tighter one down to
    # the bound's tolerance (which every query meets)
    passing = [j for j, t in enumerate(tols)
               if t > bound_tol and _rms(beyond[j]) <= rtol * rms / SAFETY]  # fmt: skip
    # the estimate leaves out every centre beyond the radius, a sum builds in more (whole cells):
    # it is conservative, so the probes also try up to LOOSER rungs above its choice
    first = max(0, passing[0] - LOOSER) if passing else len(tols)
    ladder = [t for t in tols[first:] if t > bound_tol] + [bound_tol]
    for tol in ladder:  # loosest first: the first that the probes accept
        built = build(tol)
        error = _rms(built(q) - exact) / rms
        if error <= rtol / SAFETY or tol == bound_tol:
            return Accuracy(tol, error, bound_tol, int(q.shape[0]), built)
    raise AssertionError("unreachable: the ladder ends at the bound's tolerance")


def _beyond(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    q: Tensor,
    lengthscale: Tensor,
    radii: list[float],
    block: int = 1 << 22,
) -> Tensor:
    """The sum of the terms beyond each of ``radii`` [K] (in lengthscales, non-decreasing: the
    ladder's) at the probes q: [K, P, A], float64, in one pass over blocks of centres."""
    p, a = q.shape[0], coefficients.shape[1]
    edges = torch.tensor(radii, dtype=torch.float64, device=q.device)
    if bool((edges.diff() < 0).any()):
        raise ValueError("radii must be non-decreasing")
    bins = torch.zeros(p, len(radii) + 1, a, dtype=torch.float64, device=q.device)
    step = max(1, block // max(p, 1))
    zq = (q / lengthscale).double()
    for s in range(0, centres.shape[0], step):
        c, w = centres[s : s + step], coefficients[s : s + step].double()
        k = kernel.gram(q, c).double()  # [P, n]
        dist = torch.cdist(zq, (c / lengthscale).double())  # [P, n] in lengthscales
        # bin i holds the terms with edges[i - 1] < dist <= edges[i] (bin K: beyond them all)
        index = torch.bucketize(dist, edges)
        terms = k[:, :, None] * w[None]  # [P, n, A]
        bins.scatter_add_(1, index[:, :, None].expand(-1, -1, a), terms)
    # the terms beyond edges[i] are bins i + 1 .. K: suffix sums
    return bins.flip(1).cumsum(1).flip(1)[:, 1:].transpose(0, 1)  # [K, P, A]
