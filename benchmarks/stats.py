"""Statistics over seeds for the benchmark suite: the mean and the interquartile mean (IQM) with
95% stratified bootstrap intervals, as rliable computes them (Agarwal et al. 2021), and the
verdict of one learner against another from their intervals; for counts of successes (the
near-optimal seeds of an ablation row), the Wilson score interval of a proportion and Newcombe's
interval of the difference of two (``proportion_difference``): whether a row measured again lost
or gained beyond the noise of two samples of seeds.

Scores are arrays [runs, tasks] (one column per task: a suite cell is one task, so one column).
The stratified bootstrap resamples the runs with replacement within each task, recomputes the
statistic, and takes the 2.5th and 97.5th percentiles of the resampled values (rliable's
``StratifiedBootstrap`` with its default percentile interval). ``tests/test_suite.py`` checks
these against rliable on fixed arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from statistics import NormalDist
from typing import Literal, NamedTuple

import numpy as np

__all__ = ["Interval", "interval", "iqm", "mean", "proportion_difference", "verdict", "wilson"]

Statistic = Callable[[np.ndarray], float]


def _scores(scores: np.ndarray | list) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    x = x.reshape(-1, 1) if x.ndim == 1 else x
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"scores must be [runs] or [runs, tasks] with runs >= 1, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("scores must be finite")
    return x


def mean(scores: np.ndarray) -> float:
    """The mean over runs and tasks."""
    return float(np.mean(scores))


def iqm(scores: np.ndarray) -> float:
    """The interquartile mean: the mean of the scores (all runs and tasks together) left after
    cutting int(0.25 n) from each end of the sorted n scores (``scipy.stats.trim_mean(x, 0.25)``,
    rliable's ``aggregate_iqm``)."""
    x = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


class Interval(NamedTuple):
    """A point estimate and its 95% interval."""

    estimate: float
    low: float
    high: float


def interval(
    scores: np.ndarray | list, statistic: Statistic = iqm, reps: int = 2000, seed: int = 0,
    confidence: float = 0.95,
) -> Interval:  # fmt: skip
    """The statistic of ``scores`` [runs] or [runs, tasks] with its stratified bootstrap
    percentile interval (``reps`` resamples of the runs within each task)."""
    x = _scores(scores)
    rng = np.random.default_rng(seed)
    runs, tasks = x.shape
    picks = rng.integers(0, runs, size=(reps, runs, tasks))  # run index per (resample, task)
    resampled = np.take_along_axis(x[None].repeat(reps, 0), picks, axis=1)
    values = np.array([statistic(r) for r in resampled])
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(values, [tail, 100 - tail])
    return Interval(statistic(x), float(low), float(high))


def verdict(learner: Interval, peer: Interval) -> Literal["ahead", "tied", "behind"]:
    """``ahead`` when the learner's interval lies wholly above the peer's, ``behind`` when wholly
    below, ``tied`` when they overlap (higher is better)."""
    if learner.low > peer.high:
        return "ahead"
    if learner.high < peer.low:
        return "behind"
    return "tied"


def _count(successes: int, trials: int, confidence: float) -> None:
    counts = isinstance(successes, int) and isinstance(trials, int)
    if not counts or not 0 <= successes <= trials or trials < 1:
        raise ValueError(f"need integers 0 <= successes <= trials >= 1, got {successes}/{trials}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def wilson(successes: int, trials: int, confidence: float = 0.95) -> Interval:
    """The proportion k/n with its Wilson score interval: the p whose score test
    |k/n - p| <= z sqrt(p (1 - p) / n) does not reject, z the normal quantile of the confidence
    (inside [0, 1], not degenerate at k = 0 or n, unlike the Wald interval)."""
    _count(successes, trials, confidence)
    z, n = NormalDist().inv_cdf(0.5 + confidence / 2), trials
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return Interval(p, float(max(centre - half, 0.0)), float(min(centre + half, 1.0)))


def proportion_difference(k1: int, n1: int, k2: int, n2: int, confidence: float = 0.95) -> Interval:
    """p1 - p2 = k1/n1 - k2/n2 with Newcombe's hybrid score interval (Newcombe 1998, method
    10): each proportion's Wilson limits (l_i, u_i) combined as
    [d - sqrt((p1 - l1)^2 + (u2 - p2)^2), d + sqrt((u1 - p1)^2 + (p2 - l2)^2)], so both samples'
    noise counts (a single sample's interval about the other's point treats that one as exact)."""
    a, b = wilson(k1, n1, confidence), wilson(k2, n2, confidence)
    d = a.estimate - b.estimate
    low = d - np.hypot(a.estimate - a.low, b.high - b.estimate)
    high = d + np.hypot(a.high - a.estimate, b.estimate - b.low)
    return Interval(d, float(low), float(high))
