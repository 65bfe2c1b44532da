"""Seconds for the kernel critic's fitted TD(lambda) fit per iteration, against one float64 Gram:
the direct solve and the sketch, a fresh basis per sweep and one basis for all sweeps.

    python -m benchmarks.critic_fit [--json reports/critic_fit.json] [--sweeps 3]

``KernelRidgeCritic`` (RBF, lengthscale 0.1, d = 2, budget 625, ridge 1e-4) on N observations
uniform in [-1, 1]^2 with a third of them at one point (the default run's batches repeat their
start state, which makes the systems near-singular), refitted ``--sweeps`` times to new targets
(as ``critic.sweeps`` does):

- ``fresh``: ``fit`` on every sweep, each drawing its own basis (``critic.basis=fresh``);
- ``shared``: one ``fitter`` and ``--sweeps`` calls of it (``critic.basis=shared``): the first
  call factors its system, later ones reuse it (the direct solve: O(N B) each; the sketch: CG
  from the last solution);

each with ``solver=direct`` (the full float64 Gram, factored) and ``solver=sketch`` (CG
preconditioned by the Gram of ``sketch_rows`` sampled rows, ``kernel_rl.rkhs.ridge``). N =
256 x 400 (the default training's batch) and 1024 x 400 (the paper experiment's). Prints each
fit's seconds and its ratio to one float64 ``X.T @ X`` of the N x B design timed in the same
process, and checks the sketch's accuracy: its last fit's objective ||Phi a - y||^2 / N +
ridge a^T K a is within tol^2 mean(y^2) of the direct solve's in the same basis.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from benchmarks.update_cost import gram_seconds
from kernel_rl import RBFKernel
from kernel_rl.objectives import KernelRidgeCritic
from kernel_rl.rkhs.design import Design

BUDGET, D, RIDGE = 625, 2, 1e-4


def critic(solver: str) -> KernelRidgeCritic:
    return KernelRidgeCritic(RBFKernel(0.1), D, ridge=RIDGE, budget=BUDGET, solver=solver)


def objective(c: KernelRidgeCritic, x: torch.Tensor, y: torch.Tensor) -> float:
    """The fit's ridge objective on the samples, in float64."""
    f, z = c.function, x.double()
    phi = Design(f.kernel, z, f.active_centres, hold=False, products=torch.float64)
    alpha = f.active_coefficients
    k_bb = f.kernel.gram(f.active_centres, f.active_centres)
    fitted = phi.apply(alpha)
    return float((fitted - y.double()[:, None]).square().mean() + RIDGE * (alpha.T @ k_bb @ alpha))


def measure(n: int, sweeps: int) -> dict:
    g = torch.Generator().manual_seed(n)
    x = torch.rand(n, D, generator=g) * 2 - 1
    x[: n // 3] = x[0]
    targets = [torch.sin(3 * x[:, 0] + s) * x[:, 1] for s in range(sweeps)]
    row: dict = {"n": n, "sweeps": sweeps, "gram_s": gram_seconds(n, BUDGET)}
    last: dict[str, float] = {}
    for solver in ("direct", "sketch"):
        start = time.perf_counter()
        fresh = critic(solver)
        for t in targets:
            fresh.fit(x, t, torch.Generator().manual_seed(0))
        row[f"fresh_{solver}_s"] = time.perf_counter() - start
        start = time.perf_counter()
        shared = critic(solver)
        refit = shared.fitter(x, torch.Generator().manual_seed(0))
        for t in targets:
            refit(t)
        row[f"shared_{solver}_s"] = time.perf_counter() - start
        last[solver] = objective(shared, x, targets[-1])  # the same basis draw for both
    tol = critic("sketch").tol
    row["objective"] = last
    row["sketch_within_tol"] = last["sketch"] <= last["direct"] + tol**2 * float(
        targets[-1].double().square().mean()
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--sweeps", type=int, default=3)
    args = parser.parse_args()
    rows = [measure(n, args.sweeps) for n in (256 * 400, 1024 * 400)]
    print(f"threads {torch.get_num_threads()}, budget {BUDGET}, d {D}, sweeps {args.sweeps}")
    print("| N | one Gram | fresh, direct | fresh, sketch | shared, direct | shared, sketch |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        cells = [
            f"{r[k]:.2f} s ({r[k] / r['gram_s']:.2f} Grams)"
            for k in ("fresh_direct_s", "fresh_sketch_s", "shared_direct_s", "shared_sketch_s")
        ]
        print(f"| {r['n']} | {r['gram_s']:.2f} s | " + " | ".join(cells) + " |")
    if not all(r["sketch_within_tol"] for r in rows):
        raise SystemExit("the sketch's fit is beyond its tolerance of the direct solve's")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"threads": torch.get_num_threads(), "rows": rows}, indent=1)
        )


if __name__ == "__main__":
    main()
