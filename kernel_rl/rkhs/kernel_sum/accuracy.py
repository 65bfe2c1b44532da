"""Kernel sums that meet an accuracy: the relative RMS error asked for, on the data at hand.

The grid's and the tree's tolerances bound the worst case of each query (k(r) times sum_i |a_i|),
which for signed, cancelling coefficients lies far above the achieved error, by a factor that
depends on the data: a user cannot know which ``tol`` gives a relative RMS error of 1e-3.
``tolerance_for`` finds one from the data, a posteriori:

1. the exact (dense) sum at ``probes`` queries drawn from the queries gives f's RMS, and so the
   bound's tolerance rtol * RMS(f), which every query meets without an estimate;
2. one index of the terms is built at that tolerance (a ``Ladder``) and gives, in one pass, the
   sums at the probes at every rung of a ladder of looser tolerances (the kernel's value halves
   per rung), so each rung's error at the probes is known exactly;
3. the loosest rung from which every tighter rung passes is taken, where a rung passes when its
   relative mean squared error on the probes plus ``SPREAD`` standard errors (of that ratio of
   means over the probes) is within rtol^2. The probes double (up to ``MAX_PROBES``) and the
   choice is made again while the spread costs more than one rung (the probes' mean alone would
   accept a rung two or more looser: a rung costs about a tenth of the query time, more probes
   N kernel evaluations each), or f^2 or the chosen rung's squared error rests on fewer than
   ``MIN_EFFECTIVE`` probes (the effective sample size (sum w)^2 / sum w^2: f living at a few
   queries, or errors at a few).

With at most ``MAX_PROBES`` queries the probes are all of them, so the check is exact (no spread).
Errors are relative to the probes' RMS of f, an estimate of the queries' RMS. The rounding of the
inputs' dtype comes on top, as in ``kernel_rl.rkhs.kernel_sum.backends``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum
from kernel_rl.rkhs.kernel_sum.tree import _kernel_code
from kernel_rl.rkhs.kernels import Kernel

__all__ = ["MAX_PROBES", "MIN_EFFECTIVE", "PROBES", "SPREAD", "Accuracy", "Ladder", "tolerance_for"]

#: queries the exact sum is computed at first
PROBES = 32
#: ... and at most (doubling while the spread of the estimate decides the rung)
MAX_PROBES = 128
#: standard errors of the probes' estimate a passing rung keeps inside rtol^2
SPREAD = 3.0
#: the effective number of probes f^2 and the chosen rung's error must rest on
MIN_EFFECTIVE = 8.0
#: the kernel's value falls this much per rung of the ladder
RUNG = 2.0


@dataclass(frozen=True)
class Ladder:
    """One index of the terms, summed at any tolerance at least the one it was built for.

    Attributes:
        values: (queries [P, d], tols [K] decreasing) -> the sums at each tolerance, [K, P, A].
        at: tol -> the sum ``queries [M, d] -> [M, A]`` at that tolerance.
    """

    values: Callable[[Tensor, list[float]], Tensor]
    at: Callable[[float], Callable[[Tensor], Tensor]]


@dataclass(frozen=True)
class Accuracy:
    """A tolerance that meets a relative RMS error.

    Attributes:
        tol: the absolute tolerance to build the sum with (0: exact).
        error: the relative RMS error it achieved on the probes (0 for an exact sum).
        bound_tol: the bound's tolerance, rtol * RMS(f) (``tol`` is at least this).
        probes: how many queries were probed.
        built: the sum at ``tol`` (None: ``tol`` is 0, sum exactly).
    """

    tol: float
    error: float
    bound_tol: float
    probes: int
    built: Callable[[Tensor], Tensor] | None = None


@torch.no_grad()
def tolerance_for(
    kernel: Kernel,
    centres: Tensor,
    coefficients: Tensor,
    queries: Tensor,
    rtol: float,
    index: Callable[[float], Ladder],
    probes: int = PROBES,
    max_probes: int = MAX_PROBES,
    generator: torch.Generator | None = None,
) -> Accuracy:
    """The loosest tolerance of the ladder (module docstring) at which the sum meets a relative
    RMS error ``rtol`` on the probes, with the sum built at it.

    Args:
        kernel: a stationary kernel the approximate backends serve.
        centres: [N, d]; coefficients: [N, A]; queries: [M, d].
        rtol: the relative RMS error asked for, > 0.
        index: ``tol -> Ladder``, the backend's index of the terms built at the tightest
            tolerance it will be asked for.
        probes, max_probes: the queries the exact sum is computed at first and at most
            (1 <= probes <= max_probes).
        generator: the probes' draw (default: a fixed seed, so the choice is reproducible).
    """
    if not (rtol > 0 and math.isfinite(rtol)):
        raise ValueError(f"rtol must be finite and > 0, got {rtol}")
    if not 1 <= probes <= max_probes:
        raise ValueError(f"need 1 <= probes <= max_probes, got {probes}, {max_probes}")
    m = queries.shape[0]
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    order = torch.randperm(m, generator=gen).to(queries.device)
    exhaustive = m <= max_probes  # every query is probed: the check is exact
    p = m if exhaustive else probes
    total = float(coefficients.abs().sum(0, dtype=torch.float64).max()) if centres.numel() else 0.0
    if total == 0 or m == 0:
        return Accuracy(0.0, 0.0, 0.0, p)
    q = queries[order[:p]]
    exact = dense_kernel_sum(kernel, centres, coefficients, q).double()
    rms = float(exact.pow(2).mean().sqrt())
    if rms == 0:
        return Accuracy(0.0, 0.0, 0.0, p)
    bound_tol = rtol * rms
    outscale = _kernel_code(kernel)[2]
    tols = [total * outscale * RUNG**-j for j in range(1, 200)]
    tols = [t for t in tols if t > bound_tol] + [bound_tol]
    ladder = index(bound_tol)
    values = ladder.values(q, tols).double()
    while True:
        rung, fits = _choose(values, exact, rtol, 0.0 if exhaustive else SPREAD)
        settled = (
            _choose(values, exact, rtol, 0.0)[0] >= rung - 1
            and min(
                _effective(exact.pow(2).mean(-1)),
                _effective((values[rung] - exact).pow(2).mean(-1)),
            )
            >= MIN_EFFECTIVE
        )
        if exhaustive or settled or p >= min(max_probes, m):
            break
        more = queries[order[p : min(2 * p, max_probes, m)]]
        p += more.shape[0]
        exact = torch.cat([exact, dense_kernel_sum(kernel, centres, coefficients, more).double()])
        values = torch.cat([values, ladder.values(more, tols).double()], 1)
    return Accuracy(tols[rung], fits, bound_tol, p, ladder.at(tols[rung]))


def _effective(w: Tensor) -> float:
    """The effective sample size (sum w)^2 / sum w^2 of weights w >= 0 (inf for all zero: no
    mass to rest on)."""
    s2 = float(w.pow(2).sum())
    return float(w.sum()) ** 2 / s2 if s2 > 0 else math.inf


def _choose(values: Tensor, exact: Tensor, rtol: float, spread: float) -> tuple[int, float]:
    """(the loosest rung from which every tighter one passes, its relative RMS error on the
    probes) for the sums at the probes per rung, values [K, P, A], and the exact ones [P, A]. The
    last rung, the bound's tolerance, always passes."""
    e2 = (values - exact).pow(2).mean(-1)  # [K, P]
    f2 = exact.pow(2).mean(-1)  # [P]
    ratio = e2.mean(1) / f2.mean()  # the relative mean squared error per rung
    se = torch.zeros_like(ratio)
    if spread > 0 and e2.shape[1] > 1:  # the delta method's standard error of a ratio of means
        se = (e2 - ratio[:, None] * f2).std(1) / math.sqrt(e2.shape[1]) / f2.mean()
    fails = (ratio + spread * se > rtol**2).nonzero().flatten().tolist()
    rung = min(fails[-1] + 1, len(ratio) - 1) if fails else 0
    return rung, float(ratio[rung].sqrt())
