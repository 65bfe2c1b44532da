"""Seconds for one full functional update against the number N of new kernels (issue [learn]).

    python benchmarks/update_cost.py [--json reports/update_cost.json] [--quick]

One ``FunctionalOptimizer.step`` on a policy holding B = 2000 kernels (d = 2, RBF, lengthscale
0.1), from a functional gradient of N new kernels with signed coefficients (like a real
gradient): direction on a basis of 625 kernels (random visited points), step, merge, and the
compression of f + eta d back to B kernels. Learners timed:

- ``vanilla``: g projected on the basis, RKHS-norm step;
- ``natural``: the natural direction (Fisher from all N steps), KL step (exact KL line search);
- ``samples`` (the paper's unprojected update, g itself with its O(N^2) norm), up to N = 3e4.

Each learner also runs with its plain kernel sums (g at the basis, d at the samples, norms)
through the cutoff grid (``+grid``: ``SumRule("auto", atol=1e-4)``, the grid where ``auto``
takes it), beside the exact dense sums, with the error that achieves: the RMS difference of the
updated f from the exactly updated one (same seed, same draws) on 2000 points of [-1, 1]^2,
relative to the RMS of that f.

Prints and writes each N's seconds and the fitted log-log slope per learner (the target for the
linear-cost learners: <= 1.2).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Categorical

from kernel_rl import RBFKernel, make_kernel_actor, policy_of
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim import Basis, FunctionalOptimizer, NaturalDirection, StepRule, VanillaDirection
from kernel_rl.rkhs.compression import RandomSubset
from kernel_rl.rkhs.expansion import SumRule

B, BASIS, D = 2000, 625, 2


def make_policy(seed: int):
    g = torch.Generator().manual_seed(seed)
    actor = make_kernel_actor(Categorical(2), D, RBFKernel(0.1), capacity=2 * B + BASIS)
    f = policy_of(actor).function
    f.add_(torch.rand(B, D, generator=g) * 2 - 1, torch.randn(B, 1, generator=g) * 0.1)
    return actor, f


def gradient(f, n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed + 1)
    centres = torch.rand(n, D, generator=g) * 2 - 1
    with torch.no_grad():
        values = f(centres)
    p = torch.sigmoid(values[:, 0])
    action = (torch.rand(n, generator=g) < p).long()
    advantage = torch.randn(n, generator=g, dtype=torch.float64).float()
    score = (action.float() - p).unsqueeze(-1)
    return TensorDict(
        {
            "centres": centres,
            "coefficients": advantage[:, None] * score / 100,
            "values": values,
            "action": action,
            "weight": advantage / 100 / n,
            "scale": torch.full((n,), 1.0 / 100),
        },
        batch_size=[n],
    )


PROBE = torch.rand(2000, D, generator=torch.Generator().manual_seed(123)) * 2 - 1


def time_update(learner: str, n: int, seed: int = 0) -> tuple[float, torch.Tensor]:
    """(seconds of one update, the updated f at ``PROBE``)."""
    learner, _, sums = learner.partition("+")
    actor, f = make_policy(seed)
    gen = torch.Generator().manual_seed(seed)
    if learner == "natural":
        direction, step, basis = NaturalDirection(1e-3), StepRule("kl", max_kl=0.1), "batch"
    else:
        direction, step = VanillaDirection(), StepRule("norm", delta=1.0)
        basis = "samples" if learner == "samples" else "batch"
    opt = FunctionalOptimizer(
        f, HeadGeometry(actor), direction, step, Basis(basis, BASIS, gen),
        compressor=RandomSubset(B, generator=gen), generator=gen,
        sums=SumRule("auto", 1e-4) if sums == "grid" else SumRule(),
    )  # fmt: skip
    g = gradient(f, n, seed)
    start = time.perf_counter()
    opt.step(g)
    seconds = time.perf_counter() - start
    with torch.no_grad():
        return seconds, f(PROBE)


def slope(ns: list[int], seconds: list[float]) -> float:
    x = [math.log(n) for n in ns]
    y = [math.log(s) for s in seconds]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sum(
        (a - mx) ** 2 for a in x
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the figures to this file")
    parser.add_argument("--quick", action="store_true", help="N up to 1e5")
    args = parser.parse_args()
    sizes = {
        "vanilla": [10_000, 100_000, 1_000_000],
        "natural": [10_000, 100_000, 1_000_000],
        "samples": [3_000, 10_000, 30_000],
        "vanilla+grid": [10_000, 100_000, 1_000_000],
        "natural+grid": [10_000, 100_000, 1_000_000],
        "samples+grid": [3_000, 10_000, 30_000, 100_000],
    }
    if args.quick:
        sizes = {k: [n for n in v if n <= 100_000] for k, v in sizes.items()}
    report = {"B": B, "basis": BASIS, "d": D, "threads": torch.get_num_threads(), "learners": {}}
    exact_f: dict[tuple[str, int], torch.Tensor] = {}
    for learner, ns in sizes.items():
        time_update(learner, ns[0])  # warm-up
        runs = [time_update(learner, n) for n in ns]
        seconds = [t for t, _ in runs]
        s = slope(ns, seconds)
        row: dict = {"N": ns, "seconds": seconds, "slope": s}
        base, _, sums = learner.partition("+")
        errors = []
        for n, (_, values) in zip(ns, runs, strict=True):
            if not sums:
                exact_f[base, n] = values
            elif (base, n) in exact_f:  # the exact update of the same seed ran
                ref = exact_f[base, n]
                errors.append(float((values - ref).pow(2).mean().sqrt() / ref.pow(2).mean().sqrt()))
            else:
                errors.append(None)
        cells = ", ".join(f"N={n:.0e}: {t:.2f} s" for n, t in zip(ns, seconds, strict=True))
        if sums:
            row["rel_rms_vs_exact"] = errors
            cells += " (rel. RMS vs exact: " + ", ".join(
                "not run" if e is None else f"{e:.1e}" for e in errors
            ) + ")"  # fmt: skip
        report["learners"][learner] = row
        print(f"{learner:13s} {cells}; log-log slope {s:.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
