"""What one update costs: against its unavoidable arithmetic, by phase, and against N.

    python -m benchmarks.update_cost [--json reports/update_cost.json] [--quick]
    python -m benchmarks.update_cost --roofline-only [--iterations K] [overrides ...]

**Roofline** (first): the default training run (``python train.py``, or the config the
overrides give; ``--iterations`` times only its first K), each iteration's seconds split into
its phases (``time/*`` metrics: collect, critic, gradient, direction, step, compression, eval),
and the update's and the critic's seconds divided by the seconds of one float64 ``X.T @ X`` of
the same N x B design (N visited steps per batch, B the basis size), timed in the same process
right after each update (the host's speed drifts: one timing at the end ranged 0.57-1.10 s
between two runs on the same host): the update's unavoidable arithmetic is about that product
(the critic's normal equations and the natural direction's Fisher term are each one). It also
prints the run's wall time (its own clock, less the Grams timed inside it) in seconds and in
Grams, and the error of the design's float32 Gram against float64's there.

**Scaling** (then):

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
from torchrl.data import Categorical

from benchmarks.suite import provenance
from kernel_rl import RBFKernel, make_kernel_actor, policy_of
from kernel_rl.gradient import FunctionalGradient
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim import (
    FunctionalOptimizer,
    KLStep,
    NaturalDirection,
    NormStep,
    VanillaDirection,
    make_basis,
)
from kernel_rl.rkhs.compression import RandomSubset
from kernel_rl.rkhs.expansion import SumRule

B, BASIS, D = 2000, 625, 2
PHASES = ("collect", "critic", "gradient", "direction", "step", "compression", "parametric", "eval")


def gram_seconds(n: int, b: int, repeats: int = 3) -> float:
    """The fastest of ``repeats`` float64 ``X.T @ X`` of an n x b matrix."""
    x = torch.randn(n, b, dtype=torch.float64)
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        x.T @ x
        best = min(best, time.perf_counter() - start)
    return best


def float32_gram_error(n: int, b: int, lengthscale: float, seed: int = 0) -> float:
    """The relative error (Frobenius) of a held design's float32 Fisher-weighted Gram against
    float64 products, at n samples and b basis points of [-1, 1]^2 (RBF)."""
    from kernel_rl.rkhs.design import Design

    g = torch.Generator().manual_seed(seed)
    samples = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    basis = torch.rand(b, 2, generator=g, dtype=torch.float64) * 2 - 1
    w = torch.rand(n, generator=g, dtype=torch.float64) * 0.25 / 256  # p(1 - p) / n
    kernel = RBFKernel(lengthscale).double()
    exact = Design(kernel, samples, basis, hold=False, products=torch.float64).gram(w)
    fast = Design(kernel, samples, basis, hold=True, products=torch.float32).gram(w)
    return float((fast - exact).norm() / exact.norm())


def roofline(overrides: list[str], iterations: int | None = None) -> dict:
    """Times the run the overrides configure (``iterations`` of it; None: all, as ``python
    train.py`` runs it; see the module docstring); returns each iteration's phases, the Gram's
    seconds, the update's and the critic's ratios to it, and the run's wall time in seconds and
    in Grams."""
    import tempfile

    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.loop import run
    from kernel_rl.run.validation import validate

    length = [] if iterations is None else [f"algorithm.iterations={iterations}"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = validate(compose_config([
            *overrides, *length, f"run_dir={tmp}", f"threads={torch.get_num_threads()}",
            "plots=false", "logger.progress=false", "eval.stop_near_optimal=false",
        ]))  # fmt: skip
        n = int(cfg.env.batch_size) * int(cfg.env.max_steps)
        grams: list[float] = []  # timed right after each update: the host's speed drifts
        spent = [0.0]  # the seconds of those timings, inside the run's clock

        def after(actor, state) -> None:
            start = time.perf_counter()
            grams.append(gram_seconds(n, int(state.history[-1]["train/basis_size"])))
            spent[0] += time.perf_counter() - start

        states = []
        run(cfg, on_iteration=lambda actor, state: (states.append(state), after(actor, state)))
    history = states[-1].history
    b = int(history[-1]["train/basis_size"])
    rows = []
    for h, gram in zip(history, grams, strict=True):
        phases = {p: float(h.get(f"time/{p}_s", 0.0)) for p in PHASES}
        update = float(h["time/update_s"])
        rows.append({"iteration": h["iteration"], "update_s": update, "phases_s": phases,
                     "gram_s": gram, "ratio": update / gram,
                     "critic_ratio": phases["critic"] / gram})  # fmt: skip
    gram = median(grams)
    # the run's own clock (collection, updates, evaluations), less the Gram timings inside it
    wall = float(states[-1].wall_time_s) - spent[0]
    return {"overrides": overrides, "N": n, "B": b, "gram_s": gram, "iterations": rows,
            "ratio_median": median([r["ratio"] for r in rows]),
            "critic_ratio_median": median([r["critic_ratio"] for r in rows]),
            "train_wall_s": wall, "train_wall_grams": wall / gram,
            "float32_gram_rel_error": float32_gram_error(n, b, 0.1)}  # fmt: skip


def median(values: list[float]) -> float:
    """The middle value (the upper one of an even count)."""
    return sorted(values)[len(values) // 2]


def print_roofline(r: dict) -> None:
    print(f"roofline: {' '.join(r['overrides']) or 'python train.py'}; N = {r['N']:,}, "
          f"B = {r['B']}; one float64 X.T @ X (median): {r['gram_s']:.2f} s", flush=True)  # fmt: skip
    for row in r["iterations"]:
        split = ", ".join(f"{p} {s:.2f}" for p, s in row["phases_s"].items() if s > 0)
        print(f"  iteration {row['iteration']}: update {row['update_s']:.2f} s = "
              f"{row['ratio']:.1f}x the Gram timed after it ({row['gram_s']:.2f} s; {split} s)",
              flush=True)  # fmt: skip
    print(f"  median update / Gram: {r['ratio_median']:.1f}x, critic / Gram: "
          f"{r['critic_ratio_median']:.2f}x; the run's wall time {r['train_wall_s']:.1f} s = "
          f"{r['train_wall_grams']:.0f} Grams; the design's float32 Gram against float64's at "
          f"this N x B: relative error {r['float32_gram_rel_error']:.1e}", flush=True)  # fmt: skip


def make_policy(seed: int):
    g = torch.Generator().manual_seed(seed)
    actor = make_kernel_actor(Categorical(2), D, RBFKernel(0.1), capacity=2 * B + BASIS)
    f = policy_of(actor).function
    f.add_(torch.rand(B, D, generator=g) * 2 - 1, torch.randn(B, 1, generator=g) * 0.1)
    return actor, f


def gradient(f, n: int, seed: int) -> FunctionalGradient:
    g = torch.Generator().manual_seed(seed + 1)
    centres = torch.rand(n, D, generator=g) * 2 - 1
    with torch.no_grad():
        values = f(centres)
    p = torch.sigmoid(values[:, 0])
    action = (torch.rand(n, generator=g) < p).long()
    advantage = torch.randn(n, generator=g, dtype=torch.float64).float()
    score = (action.float() - p).unsqueeze(-1)
    return FunctionalGradient(
        centres=centres,
        coefficients=advantage[:, None] * score / 100,
        outputs=values,
        action=action,
        weight=advantage / 100 / n,
        scale=torch.full((n,), 1.0 / 100),
        batch_size=[n],
    )


PROBE = torch.rand(2000, D, generator=torch.Generator().manual_seed(123)) * 2 - 1


def time_update(learner: str, n: int, seed: int = 0) -> tuple[float, torch.Tensor]:
    """(seconds of one update, the updated f at ``PROBE``)."""
    learner, _, sums = learner.partition("+")
    actor, f = make_policy(seed)
    gen = torch.Generator().manual_seed(seed)
    if learner == "natural":
        direction, step, basis = NaturalDirection(1e-3), KLStep(max_kl=0.1), "batch"
    else:
        direction, step = VanillaDirection(), NormStep(delta=1.0)
        basis = "samples" if learner == "samples" else "batch"
    opt = FunctionalOptimizer(
        f, HeadGeometry(actor), direction, step, make_basis(basis, BASIS, gen),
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
    parser.add_argument("--roofline-only", action="store_true", help="skip the scaling table")
    parser.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="time this many iterations of the run (default: all of them)",
    )
    parser.add_argument("overrides", nargs="*", help="config overrides of the roofline's run")
    args = parser.parse_args()
    report: dict = {"threads": torch.get_num_threads(), **provenance()}
    report["roofline"] = roofline(args.overrides, args.iterations)
    print_roofline(report["roofline"])
    if args.roofline_only:
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=2))
        return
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
    report.update({"B": B, "basis": BASIS, "d": D, "learners": {}})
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
