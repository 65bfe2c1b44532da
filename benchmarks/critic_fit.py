"""Seconds for the kernel critic's fitted TD(lambda) fit per iteration: sweeps in one basis
against a fresh fit per sweep.

    python -m benchmarks.critic_fit [--json reports/critic_fit.json] [--sweeps 3]

``KernelRidgeCritic`` (RBF, lengthscale 0.1, d = 2, budget 625, ridge 1e-4) on N observations
uniform in [-1, 1]^2, refitted ``--sweeps`` times to new targets (as ``critic.sweeps`` does):

- ``per sweep``: ``fit`` on every sweep, each drawing a basis and accumulating and solving its
  own normal equations (O(N B^2) each): what the training loop did before 2026-12-16;
- ``one basis``: one ``fitter`` and ``--sweeps`` calls of it: the Gram K_nb^T K_nb is
  accumulated and factored at the first call, later calls cost O(N B) (the training loop now).

N = 256 x 400 (the default training's batch) and 1024 x 400 (the paper experiment's). Prints each
N's seconds and the ratio, measured in the same process, and checks that the last refit of
``one basis`` equals a fresh fit in its basis (same draws) to 1e-9 relative in the error.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from kernel_rl import RBFKernel
from kernel_rl.objectives import KernelRidgeCritic

BUDGET, D = 625, 2


def critic() -> KernelRidgeCritic:
    return KernelRidgeCritic(RBFKernel(0.1), D, ridge=1e-4, budget=BUDGET)


def measure(n: int, sweeps: int) -> dict:
    g = torch.Generator().manual_seed(n)
    x = torch.rand(n, D, generator=g) * 2 - 1
    targets = [torch.sin(3 * x[:, 0] + s) * x[:, 1] for s in range(sweeps)]
    start = time.perf_counter()
    fresh = critic()
    for t in targets:
        fresh.fit(x, t, torch.Generator().manual_seed(0))
    per_sweep = time.perf_counter() - start
    start = time.perf_counter()
    shared = critic()
    refit = shared.fitter(x, torch.Generator().manual_seed(0))
    errors = [refit(t) for t in targets]
    one_basis = time.perf_counter() - start
    check = critic().fit(x, targets[-1], torch.Generator().manual_seed(0))  # same basis draw
    agree = abs(check - errors[-1]) <= 1e-9 * abs(check)
    return {
        "n": n,
        "sweeps": sweeps,
        "per_sweep_s": per_sweep,
        "one_basis_s": one_basis,
        "ratio": per_sweep / one_basis,
        "last_error_matches_a_fresh_fit": agree,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--sweeps", type=int, default=3)
    args = parser.parse_args()
    rows = [measure(n, args.sweeps) for n in (256 * 400, 1024 * 400)]
    print(f"threads {torch.get_num_threads()}, budget {BUDGET}, d {D}, sweeps {args.sweeps}")
    print("| N | per sweep (fresh fit each) | one basis (factored once) | ratio |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['n']} | {r['per_sweep_s']:.2f} s | {r['one_basis_s']:.2f} s | {r['ratio']:.2f}x |"
        )
    if not all(r["last_error_matches_a_fresh_fit"] for r in rows):
        raise SystemExit("the shared-basis refit disagrees with a fresh fit in its basis")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"threads": torch.get_num_threads(), "rows": rows}, indent=1)
        )


if __name__ == "__main__":
    main()
