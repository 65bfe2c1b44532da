"""Kernel-sum speed quoted at the accuracy it achieves: the kd-tree against the exact dense sum.

The tree's guarantee is ``atol * sum |a|``; for signed, gradient-like coefficients that cancel,
sum |a| is far above |f| and the guarantee says little. This benchmark measures, per row, the
achieved error relative to the RMS of the exact f (max and RMS over ``--error-queries`` queries,
against a float64 dense sum; ``dense32_err`` is the float32 dense sum's own), and quotes the tree's speed at the largest ``atol`` of a grid whose
achieved relative RMS error is <= each target (1e-3 and 1e-6), printing that ``atol``.

Rows: N centres (uniform in [-1, 1]^d, or ``clustered``: 20 Gaussian blobs of width 0.1),
signed (a ~ N(0, 1)) or positive (|a|) weights, RBF with lengthscale 0.05 (d = 1, 2), 0.1 (d = 3),
0.3 (d = 6), M queries uniform in the box, float32 inputs.

    python benchmarks/kernel_sum_accuracy.py [--sizes 1e5,1e6] [--dims 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from kernel_rl.kernel_sum import KDTree, dense_kernel_sum
from kernel_rl.kernels import RBFKernel

LENGTHSCALE = {1: 0.05, 2: 0.05, 3: 0.1, 6: 0.3}
ATOLS = [1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 1e-9, 1e-10]
TARGETS = (1e-3, 1e-6)


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def centres(n: int, d: int, layout: str, gen: torch.Generator) -> torch.Tensor:
    if layout == "uniform":
        return torch.rand(n, d, generator=gen) * 2 - 1
    blobs = torch.rand(20, d, generator=gen) * 1.6 - 0.8
    pick = torch.randint(0, 20, (n,), generator=gen)
    return (blobs[pick] + 0.1 * torch.randn(n, d, generator=gen)).clamp(-1, 1)


def row(n, d, layout, signed, m, error_queries, gen) -> dict:
    h = LENGTHSCALE[d]
    kernel = RBFKernel(h)
    c = centres(n, d, layout, gen)
    a = torch.randn(n, 1, generator=gen)
    a = a if signed else a.abs()
    q = torch.rand(m, d, generator=gen) * 2 - 1
    qe = q[:error_queries]
    dense, dense_s = timed(dense_kernel_sum, kernel, c, a, q)
    exact = dense_kernel_sum(kernel.double(), c.double(), a.double(), qe.double())[:, 0]
    rms = float(exact.pow(2).mean().sqrt())
    dense_err = dense[:error_queries, 0].double() - exact
    tree, build_s = timed(KDTree, kernel, c, a)
    out = {
        "N": n, "d": d, "layout": layout, "signed": signed, "queries": m, "lengthscale": h,
        "dense_s": dense_s, "tree_build_s": build_s, "rms_f": rms,
        "dense_float32_rel_rms": float(dense_err.pow(2).mean().sqrt()) / rms,
        "sum_abs_a_over_rms_f": float(a.abs().sum()) / rms, "atols": [],
    }  # fmt: skip
    for atol in ATOLS:
        err = tree(qe, atol).double()[:, 0] - exact
        _, query_s = timed(tree, q, atol)
        out["atols"].append(
            {
                "atol": atol,
                "rel_max": float(err.abs().max()) / rms,
                "rel_rms": float(err.pow(2).mean().sqrt()) / rms,
                "query_s": query_s,
                "dense_over_query": dense_s / query_s,
                "dense_over_build_query": dense_s / (build_s + query_s),
            }
        )
        if out["atols"][-1]["rel_rms"] <= min(TARGETS):
            break
    for target in TARGETS:
        ok = [x for x in out["atols"] if x["rel_rms"] <= target]
        out[f"at_{target:g}"] = ok[0] if ok else None  # the largest atol that reaches it
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1e5,1e6")
    parser.add_argument("--dims", default="1,2,3,6")
    parser.add_argument("--layouts", default="uniform,clustered")
    parser.add_argument("--weights", default="signed,positive")
    parser.add_argument("--queries", type=int, default=10_000)
    parser.add_argument("--error-queries", type=int, default=1000)
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    warm = KDTree(RBFKernel(0.1), torch.rand(100, 2), torch.randn(100, 1))  # compile numba once
    warm(torch.rand(10, 2), 1e-3)
    rows = []
    print(
        f"{'N':>8} {'d':>2} {'layout':>9} {'weights':>8} {'dense_s':>8} {'build_s':>8} "
        f"{'sum|a|/rms':>10} {'dense32_err':>11} | per target rel. RMS: atol, achieved rel RMS / max, query s, "
        "dense/query, dense/(build+query)"
    )
    for d in [int(x) for x in args.dims.split(",")]:
        for n in [int(float(x)) for x in args.sizes.split(",")]:
            for layout in args.layouts.split(","):
                for weights in args.weights.split(","):
                    gen = torch.Generator().manual_seed(n + d)
                    r = row(
                        n, d, layout, weights == "signed", args.queries, args.error_queries, gen
                    )
                    rows.append(r)
                    cells = []
                    for target in TARGETS:
                        x = r[f"at_{target:g}"]
                        cells.append(
                            f"<= {target:g}: not reached by atol {ATOLS[-1]:g}"
                            if x is None
                            else f"<= {target:g}: atol {x['atol']:.0e}, {x['rel_rms']:.1e} / "
                            f"{x['rel_max']:.1e}, {x['query_s']:.3f} s, "
                            f"{x['dense_over_query']:.1f}x, {x['dense_over_build_query']:.1f}x"
                        )
                    print(
                        f"{n:>8} {d:>2} {layout:>9} {weights:>8} {r['dense_s']:>8.3f} "
                        f"{r['tree_build_s']:>8.3f} {r['sum_abs_a_over_rms_f']:>10.3g} "
                        f"{r['dense_float32_rel_rms']:>11.1e} | " + " | ".join(cells),
                        flush=True,
                    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"threads": torch.get_num_threads(), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
