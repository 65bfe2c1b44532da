"""Kernel sums f(y) = sum_i a_i k(c_i, y): dense vs kd-tree vs scikit-learn's KernelDensity.

For each N (centres, uniform in [-1, 1]^d), d and atol, with M queries, float32 inputs and the RBF
kernel (lengthscale 0.05 for d=2, 0.1 for d=3, 0.3 for d=6), it measures in one run:

- ``dense_s``: the exact chunked torch sum (kernel_rl's ``dense`` backend);
- ``tree_build_s`` / ``tree_query_s``: the kd-tree, signed coefficients a ~ N(0, 1), error bound
  atol * sum |a|;
- ``tree_pos_query_s``: the same tree query on positive weights |a| (the problem sklearn solves);
- ``sklearn_s``: ``KernelDensity(kernel="gaussian", algorithm="kd_tree")`` on weights |a| with its
  absolute tolerance set to the same guarantee (atol * sum|a| on f is atol * (2 pi h^2)^(-d/2) on
  sklearn's normalised density), timed on ``--sklearn-queries`` queries and scaled to M (the
  ``sklearn_queries`` column says how many it ran);
- ``*_err``: the observed max error against a float64 dense sum, on ``--error-queries`` queries;
  ``bound``: atol * sum |a| (signed) and ``bound_pos`` (positive weights).

    python benchmarks/kernel_sum.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from kernel_rl.kernel_sum import KDTree, dense_kernel_sum
from kernel_rl.kernels import RBFKernel

LENGTHSCALE = {2: 0.05, 3: 0.1, 6: 0.3}


def timed(fn, *args):
    """(fn(*args), seconds)."""
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def sklearn_sum(c, w, q, h, atol_f):
    from sklearn.neighbors import KernelDensity

    d = c.shape[1]
    norm = (2 * math.pi * h * h) ** (-d / 2)
    kde = KernelDensity(
        kernel="gaussian", bandwidth=h, algorithm="kd_tree", atol=atol_f * norm, rtol=0.0
    )
    (_, build) = timed(kde.fit, c.numpy(), None, w.numpy())
    dens, query = timed(kde.score_samples, q.numpy())
    dens = np.exp(dens)
    return torch.from_numpy(dens) * float(w.sum()) / norm, build, query


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a subset in under a minute")
    parser.add_argument("--queries", type=int, default=10_000)
    parser.add_argument("--error-queries", type=int, default=500)
    parser.add_argument("--sklearn-queries", type=int, default=500)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    sizes = [1_000, 10_000] if args.quick else [1_000, 10_000, 100_000, 1_000_000]
    dims = [2] if args.quick else [2, 3, 6]
    m = 2_000 if args.quick else args.queries
    warm = KDTree(RBFKernel(0.1), torch.rand(100, 2), torch.randn(100, 1))  # compile numba once
    warm(torch.rand(10, 2), 1e-3)
    rows = []
    header = (
        f"{'N':>8} {'d':>2} {'atol':>6} {'dense_s':>8} {'build_s':>8} {'tree_s':>8} {'tree+_s':>8} "
        f"{'sklearn_s':>9} {'dense/tree':>10} {'skl/tree+':>9} {'tree_err':>9} {'bound':>9} "
        f"{'tree+_err':>9} {'skl_err':>9} {'bound+':>9}"
    )
    print(header)
    for d in dims:
        h = LENGTHSCALE[d]
        kernel = RBFKernel(h)
        for n in sizes:
            gen = torch.Generator().manual_seed(n + d)
            c = torch.rand(n, d, generator=gen) * 2 - 1
            a = torch.randn(n, 1, generator=gen)
            w = a.abs()
            q = torch.rand(m, d, generator=gen) * 2 - 1
            qe = q[: args.error_queries]
            dense, dense_s = timed(dense_kernel_sum, kernel, c, a, q)
            ref = dense_kernel_sum(kernel.double(), c.double(), a.double(), qe.double())
            ref_pos = dense_kernel_sum(kernel.double(), c.double(), w.double(), qe.double())
            tree, build_s = timed(KDTree, kernel, c, a)
            tree_pos = KDTree(kernel, c, w)
            for atol in (1e-3, 1e-6):
                _, tree_s = timed(tree, q, atol)
                _, tree_pos_s = timed(tree_pos, q, atol)
                ks = min(args.sklearn_queries, m)
                skl, _, skl_q = sklearn_sum(c.double(), w.double()[:, 0], qe[:ks].double(), h, atol)
                row = {
                    "N": n,
                    "d": d,
                    "atol": atol,
                    "queries": m,
                    "lengthscale": h,
                    "dense_s": dense_s,
                    "tree_build_s": build_s,
                    "tree_query_s": tree_s,
                    "tree_pos_query_s": tree_pos_s,
                    "sklearn_s": skl_q * m / ks,
                    "sklearn_queries": ks,
                    "dense_over_tree": dense_s / (build_s + tree_s),
                    "sklearn_over_tree_pos": (skl_q * m / ks) / tree_pos_s,
                    "dense_err": float((dense[: len(qe)].double() - ref).abs().max()),
                    "tree_err": float((tree(qe, atol).double() - ref).abs().max()),
                    "bound": atol * float(a.abs().sum()),
                    "tree_pos_err": float((tree_pos(qe, atol).double() - ref_pos).abs().max()),
                    "sklearn_err": float((skl - ref_pos[:ks, 0]).abs().max()),
                    "bound_pos": atol * float(w.sum()),
                    "dense_gevals_per_s": n * m / dense_s / 1e9,
                }
                rows.append(row)
                print(
                    f"{n:>8} {d:>2} {atol:>6.0e} {dense_s:>8.3f} {build_s:>8.3f} {tree_s:>8.3f} "
                    f"{tree_pos_s:>8.3f} {row['sklearn_s']:>9.2f} {row['dense_over_tree']:>10.1f} "
                    f"{row['sklearn_over_tree_pos']:>9.1f} {row['tree_err']:>9.2e} {row['bound']:>9.2e} "
                    f"{row['tree_pos_err']:>9.2e} {row['sklearn_err']:>9.2e} {row['bound_pos']:>9.2e}",
                    flush=True,
                )
    best = max(r["dense_gevals_per_s"] for r in rows)
    print(f"dense throughput: up to {best:.2f} G kernel evaluations/s (about 20 flops each)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"threads": torch.get_num_threads(), "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
