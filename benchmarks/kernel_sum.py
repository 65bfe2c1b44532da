"""Kernel sums f(y) = sum_i a_i k(c_i, y): speed quoted at the accuracy each backend achieves.

A bound such as atol * sum |a| says little for signed, gradient-like coefficients that cancel
(sum |a| is far above |f|), so every approximate backend is timed at the largest tolerance whose
*achieved* error, relative to the RMS of the exact f, is <= each target (1e-3 and 1e-6):
the achieved max and RMS errors are measured against a float64 dense sum on
``--error-queries`` queries, and the tolerance that reached the target is printed with them.

Backends, all timed in this run on the same data:

- ``dense``: the exact chunked torch sum (the baseline, float32; ``dense32_err`` is its own
  rounding error);
- ``grid``: the cutoff grid (d <= 3), ``tol`` an absolute error in f;
- ``tree``: the kd-tree, its ``atol * sum|a|`` expressed as the same ``tol``;
- ``sklearn``: ``KernelDensity(kernel="gaussian", algorithm="kd_tree")`` with its ``atol`` set to
  the same ``tol`` on f (positive weights only: a density), timed on ``--sklearn-queries``
  queries and scaled to M;
- ``keops``: PyKeOps' exact lazy-tensor reduction on the CPU (compiled with the system g++;
  skipped with the reason when it does not install or compile).

Each tolerance sweep stops at the first tolerance that reaches the finest target, once the
backend is slower than dense (a smaller tolerance would only be slower), or once two finer
tolerances no longer halve the error (the rounding floor of float32 inputs, ~1e-6 of RMS |f|).

Rows: N centres (uniform in [-1, 1]^d, or ``clustered``: 20 Gaussian blobs of width 0.1),
signed (a ~ N(0, 1)) or positive (|a|) weights, RBF with lengthscale 0.05 (d = 1, 2), 0.1 (d = 3),
0.3 (d = 6), M queries uniform in the box, float32 inputs.

    python -m benchmarks.kernel_sum [--sizes 1e5,1e6] [--dims 1,2,3,6] [--json reports/kernel_sum.json]

``--accuracy 1e-3`` instead asks ``kernel_sum(..., rtol=1e-3)`` for that accuracy on uniform,
clustered and a real functional gradient's centres (N from ``--sizes``, M = 4000 and
``--queries``): the achieved relative RMS error on every query and the speed against dense, on
queries and with the probes and build (``kernel_rl.rkhs.kernel_sum.accuracy``).

``--crossover`` instead times the grid (build + query, at the policy's default atol 1e-4)
against dense for N = M in 1e3 .. 1e5 (d = 1, 2, 3; signed uniform centres): the smallest N * M at
which the grid wins is what ``backend="auto"`` uses (``kernel_sum.backends.AUTO_MIN_EVALS``).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from benchmarks.suite import provenance
from kernel_rl.rkhs.kernel_sum import GridSum, KDTree, dense_kernel_sum
from kernel_rl.rkhs.kernels import RBFKernel

LENGTHSCALE = {1: 0.05, 2: 0.05, 3: 0.1, 6: 0.3}
#: tolerances in units of RMS |f|, coarse to fine
TOLS = [100, 30, 10, 3, 1, 0.3, 0.1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 1e-6, 1e-7]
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


def sweep(
    build: Callable[[float], tuple[Callable, float]],
    q: torch.Tensor,
    qe: torch.Tensor,
    exact: torch.Tensor,
    rms: float,
    dense_s: float,
    query_scale: float = 1.0,
) -> dict:
    """Per tolerance: achieved errors and seconds. ``build(tol)`` -> (sum, build seconds)."""
    points = []
    for rel in TOLS:
        fn, build_s = build(rel * rms)
        err = fn(qe).double()[:, 0] - exact
        _, query_s = timed(fn, q)
        query_s *= query_scale
        points.append(
            {
                "tol": rel * rms,
                "tol_over_rms_f": rel,
                "rel_max": float(err.abs().max()) / rms,
                "rel_rms": float(err.pow(2).mean().sqrt()) / rms,
                "build_s": build_s,
                "query_s": query_s,
                "dense_over_query": dense_s / query_s,
                "dense_over_build_query": dense_s / (build_s + query_s),
            }
        )
        floor = (  # near float32 resolution, two finer tolerances no longer halve the error
            len(points) > 2
            and points[-1]["rel_rms"] < 1e-4
            and points[-1]["rel_rms"] > 0.5 * points[-3]["rel_rms"]
        )
        if points[-1]["rel_rms"] <= min(TARGETS) or query_s > dense_s or floor:
            break  # reached; slower than dense; or at the rounding floor of the inputs' dtype
    out: dict = {"tols": points}
    for target in TARGETS:
        ok = [x for x in points if x["rel_rms"] <= target]
        out[f"at_{target:g}"] = ok[0] if ok else None  # the largest tol that reaches it
    return out


def keops_sum(h: float):
    """An exact PyKeOps RBF sum, or the reason it cannot run here."""
    try:
        from pykeops.torch import LazyTensor

        def fn(c, a, q):
            d2 = ((LazyTensor(q[:, None, :] / h) - LazyTensor(c[None, :, :] / h)) ** 2).sum(-1)
            return ((-0.5 * d2).exp() * LazyTensor(a[None, :, :])).sum(1)

        fn(torch.rand(10, 2), torch.rand(10, 1), torch.rand(3, 2))  # compiles now, or fails
        return fn
    except Exception as err:  # noqa: BLE001  (ImportError, a compiler error, ...): the reason
        return f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:200]


def row(n, d, layout, signed, m, error_queries, sklearn_queries, gen) -> dict:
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
    total = float(a.abs().sum())
    out: dict = {
        "N": n, "d": d, "layout": layout, "signed": signed, "queries": m, "lengthscale": h,
        "dense_s": dense_s, "rms_f": rms, "sum_abs_a_over_rms_f": total / rms,
        "dense_float32_rel_rms": float(dense_err.pow(2).mean().sqrt()) / rms,
    }  # fmt: skip

    def tree(tol):
        t, build_s = timed(KDTree, kernel, c, a)
        return (lambda x: t(x, tol / total)), build_s

    def grid(tol):
        return timed(GridSum, kernel, c, a, tol)

    out["tree"] = sweep(tree, q, qe, exact, rms, dense_s)
    out["grid"] = sweep(grid, q, qe, exact, rms, dense_s) if d <= 3 else "d > 3: not served"
    if not signed:
        from sklearn.neighbors import KernelDensity

        norm = total * (2 * math.pi * h * h) ** (d / 2)  # f = norm * sklearn's density
        qs = q[:sklearn_queries].numpy().astype(np.float64)

        def sk(tol):
            kde, build_s = timed(
                lambda: KernelDensity(
                    kernel="gaussian", bandwidth=h, algorithm="kd_tree", atol=tol / norm, rtol=0
                ).fit(c.numpy(), sample_weight=a[:, 0].numpy())
            )
            return (lambda x: torch.from_numpy(
                norm * np.exp(kde.score_samples(x.numpy().astype(np.float64)))
            )[:, None]), build_s  # fmt: skip

        out["sklearn"] = sweep(
            sk, torch.from_numpy(qs), qe, exact, rms, dense_s, query_scale=m / len(qs)
        )
        out["sklearn"]["queries_timed"] = len(qs)
    keops = keops_sum(h)
    if isinstance(keops, str):
        out["keops"] = f"skipped: {keops}"
    elif n > 100_000 and d != 2:
        out["keops"] = "not timed: N > 1e5 off the d = 2 rows (slower than dense everywhere)"
    else:
        keops(c[:100], a[:100], q[:10])  # compiles for this d: then time one call
        values, keops_s = timed(keops, c, a, q)
        err = values[:error_queries, 0].double() - exact
        out["keops"] = {
            "query_s": keops_s,
            "dense_over_query": dense_s / keops_s,
            "rel_rms": float(err.pow(2).mean().sqrt()) / rms,
        }
    return out


def grid_sum(kernel, c, a, q, atol: float = 1e-4):
    """Build and query a grid within atol * sum|a| (the policy's default atol)."""
    return GridSum(kernel, c, a, atol * float(a.abs().sum()))(q)


def crossover(path: str | None) -> None:
    rows = []
    for d in (1, 2, 3):
        kernel = RBFKernel(LENGTHSCALE[d])
        for n in (1_000, 3_000, 10_000, 30_000, 100_000):
            gen = torch.Generator().manual_seed(n + d)
            c, a = centres(n, d, "uniform", gen), torch.randn(n, 1, generator=gen)
            q = torch.rand(n, d, generator=gen) * 2 - 1
            _, dense_s = timed(dense_kernel_sum, kernel, c, a, q)
            _, grid_s = timed(grid_sum, kernel, c, a, q)
            rows.append({"d": d, "N": n, "M": n, "dense_s": dense_s, "grid_s": grid_s})
            print(f"d={d} N=M={n:.0e} (N*M={n * n:.0e}): dense {dense_s:.3f} s, grid "
                  f"{grid_s:.3f} s, dense/grid {dense_s / grid_s:.2f}x", flush=True)  # fmt: skip
    write_json(path, {"rows": rows})


def write_json(path: str | None, figures: dict) -> None:
    """Write ``figures`` to ``path`` (nothing without one), with the thread count, the commit
    and the command that measured them."""
    if path:
        with open(path, "w") as fh:
            json.dump({"threads": torch.get_num_threads(), **provenance(), **figures}, fh, indent=1)


def cell(result, target) -> str:
    if isinstance(result, str):
        return result
    x = result[f"at_{target:g}"]
    if x is None:
        last = result["tols"][-1]
        return (
            f"not reached: stopped at tol {last['tol_over_rms_f']:g}rms, rel RMS "
            f"{last['rel_rms']:.1e}, {last['dense_over_query']:.1f}x"
        )
    return (
        f"tol {x['tol_over_rms_f']:g}rms: {x['rel_rms']:.1e}/{x['rel_max']:.1e} "
        f"{x['dense_over_query']:.1f}x ({x['dense_over_build_query']:.1f}x w/ build)"
    )


def gradient_expansion(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A real functional gradient's centres [n, 2] and coefficients [n, 1]: the batches of the
    default training run (``python train.py``'s config, the policy at f = 0), one iteration's
    gradient after another until n terms (float32)."""
    import tempfile

    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.components import build
    from kernel_rl.run.validation import validate

    with tempfile.TemporaryDirectory() as tmp:
        cfg = validate(compose_config([f"run_dir={tmp}", "logger.progress=false", "critic=none",
                                       "algorithm.baseline=mean"]))  # fmt: skip
        components = build(cfg, Path(tmp))
        cs, cf = [], []
        while sum(len(c) for c in cs) < n:
            batch = next(components.batches)
            g = components.learner.loss(batch.reshape(-1, batch.shape[-1]))["gradient"]
            keep = g.coefficients.abs().sum(1) > 0
            cs.append(g.centres[keep].float())
            cf.append(g.coefficients[keep].float())
        components.collector.shutdown()
    return torch.cat(cs)[:n], torch.cat(cf)[:n]


def tile_costs(kernel, c: torch.Tensor, a: torch.Tensor, calls: int = 300) -> tuple[float, float]:
    """What one of the grid's tile calls costs beyond its kernel evaluations, in evaluations of
    a large dense block: (per call, per centre gathered), which ``kernel_sum.grid.TILE_CALL`` and
    ``TILE_CENTRE`` model. One-query calls through the grid's own gather and masked sum over 5
    ranges of 20 and of 4000 centres, against one 2048 x 2^17 block."""
    q = torch.rand(2048, c.shape[1], dtype=c.dtype) * 2 - 1
    _, big_s = timed(dense_kernel_sum, kernel, c[: 1 << 17], a[: 1 << 17], q)
    per_eval = big_s / (2048 * min(len(c), 1 << 17))
    grid = GridSum(kernel, c, a, 1e-6 * float(a.abs().sum()))
    out = torch.zeros(calls, a.shape[1], dtype=a.dtype)
    per_call = {}
    for width in (20, 4000):
        starts = [torch.randint(0, len(c) - width, (5,)).tolist() for _ in range(calls)]
        begin = time.perf_counter()
        for i, row in enumerate(starts):
            idx = torch.cat([torch.arange(s, s + width) for s in row])
            cs, ws = grid._gather(idx)
            out[i : i + 1] = dense_kernel_sum(
                kernel, cs, ws, q[i : i + 1], threshold=grid.threshold
            )
        per_call[5 * width] = (time.perf_counter() - begin) / calls / per_eval
    (n1, t1), (n2, t2) = sorted(per_call.items())
    centre = (t2 - t1) / (n2 - n1) - 1  # one evaluation per centre is the sum's own work
    return t1 - n1 * (centre + 1), centre


def accuracy(n: int, query_counts: list[int], rtol: float, path: str | None) -> None:
    """``kernel_sum(..., rtol=rtol)`` (grid backend) on three centre distributions: uniform and
    clustered signed (N centres in [-1, 1]^2) and a real functional gradient's (the default run's
    batches); its achieved relative RMS error against the float64 dense sum on every query, and
    its speed against the float32 dense sum, on queries and with its probes and build; and the
    grid's tile costs in kernel evaluations (``tile_costs``), measured in the same run."""
    from kernel_rl.rkhs.kernel_sum import kernel_sum
    from kernel_rl.rkhs.kernel_sum.accuracy import tolerance_for
    from kernel_rl.rkhs.kernel_sum.backends import BACKENDS
    from kernel_rl.rkhs.kernel_sum.grid import TILE_CALL, TILE_CENTRE

    kernel = RBFKernel(LENGTHSCALE[2])
    rows = []
    gen = torch.Generator().manual_seed(7)
    sets = {
        "uniform": (centres(n, 2, "uniform", gen), torch.randn(n, 1, generator=gen)),
        "clustered": (centres(n, 2, "clustered", gen), torch.randn(n, 1, generator=gen)),
        "gradient": gradient_expansion(min(n, 102_400)),
    }
    warm = sets["uniform"][0][:20_000], sets["uniform"][1][:20_000]
    kernel_sum(kernel, *warm, warm[0][:2000], backend="grid", rtol=rtol)  # first-call costs
    call, centre = tile_costs(kernel, *sets["uniform"])
    print(f"a grid tile's call costs {call:,.0f} kernel evaluations (TILE_CALL = {TILE_CALL:,}) "
          f"and {centre:.1f} per centre (TILE_CENTRE = {TILE_CENTRE})")  # fmt: skip
    for name, (c, a) in sets.items():
        for m in query_counts:
            q = torch.rand(m, 2, generator=gen) * 2 - 1
            exact64 = dense_kernel_sum(kernel.double(), c.double(), a.double(), q.double())
            dense, dense_s = timed(dense_kernel_sum, kernel, c, a, q)
            fast, total_s = timed(functools.partial(kernel_sum, backend="grid", rtol=rtol),
                                  kernel, c, a, q)  # fmt: skip
            index = functools.partial(BACKENDS.get("grid").ladder, kernel, c, a, block=1 << 20)
            met, search_s = timed(tolerance_for, kernel, c, a, q, rtol, index)
            assert met.built is not None
            _, query_s = timed(met.built, q)
            err = float((fast.double() - exact64).pow(2).mean().sqrt()
                        / exact64.pow(2).mean().sqrt())  # fmt: skip
            row = {"centres": name, "N": int(c.shape[0]), "M": m, "rtol": rtol,
                   "achieved_rel_rms": err, "probes": met.probes,
                   "probe_estimate": met.error, "tol_over_bound": met.tol / met.bound_tol,
                   "dense_s": dense_s, "query_s": query_s, "search_s": search_s,
                   "with_probes_and_build_s": total_s, "speedup_query": dense_s / query_s,
                   "speedup_total": dense_s / total_s}  # fmt: skip
            rows.append(row)
            print(f"{name:9s} N={row['N']:.1e} M={m}: achieved rel RMS {err:.1e} (asked "
                  f"{rtol:g}; {met.probes} probes estimated {met.error:.1e}; tol "
                  f"{met.tol / met.bound_tol:.0f}x the bound's), dense {dense_s:.2f} s, search "
                  f"{search_s:.2f} s, {row['speedup_query']:.1f}x on queries, "
                  f"{row['speedup_total']:.1f}x with probes and build", flush=True)  # fmt: skip
    write_json(path, {"tile_call": call, "tile_centre": centre, "rows": rows})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1e5,1e6")
    parser.add_argument(
        "--big-dims", default="1,2,3,6", help="the dims at which sizes above 1e5 run"
    )
    parser.add_argument("--dims", default="1,2,3,6")
    parser.add_argument("--layouts", default="uniform,clustered")
    parser.add_argument("--weights", default="signed,positive")
    parser.add_argument("--queries", type=int, default=10_000)
    parser.add_argument("--error-queries", type=int, default=1000)
    parser.add_argument("--sklearn-queries", type=int, default=300)
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--crossover", action="store_true", help="grid vs dense by N * M")
    parser.add_argument("--accuracy", type=float, metavar="RTOL",
                        help="kernel_sum(rtol=RTOL) on three centre distributions at the first "
                        "of --sizes, M = 4000 and --queries")  # fmt: skip
    args = parser.parse_args()
    if args.crossover:
        return crossover(args.json)
    if args.accuracy:
        n = int(float(args.sizes.split(",")[0]))
        return accuracy(n, [4000, args.queries], args.accuracy, args.json)
    warm = KDTree(RBFKernel(0.1), torch.rand(100, 2), torch.randn(100, 1))  # compile numba once
    warm(torch.rand(10, 2), 1e-3)
    rows = []
    print(
        "per target achieved relative RMS error: the largest tol (in RMS |f|) reaching it, "
        "achieved rel RMS / rel max, dense / query seconds"
    )
    for d in [int(x) for x in args.dims.split(",")]:
        for n in [int(float(x)) for x in args.sizes.split(",")]:
            if n > 100_000 and str(d) not in args.big_dims.split(","):
                continue
            for layout in args.layouts.split(","):
                for weights in args.weights.split(","):
                    gen = torch.Generator().manual_seed(n + d)
                    r = row(
                        n, d, layout, weights == "signed", args.queries, args.error_queries,
                        args.sklearn_queries, gen,
                    )  # fmt: skip
                    rows.append(r)
                    keops = r["keops"]
                    print(
                        f"N={n:.0e} d={d} {layout} {weights}: dense {r['dense_s']:.2f} s "
                        f"(float32 err {r['dense_float32_rel_rms']:.0e}), sum|a|/rms "
                        f"{r['sum_abs_a_over_rms_f']:.3g}; keops "
                        + (keops if isinstance(keops, str) else f"{keops['dense_over_query']:.1f}x")
                    )
                    for name in ("grid", "tree", "sklearn"):
                        if name in r:
                            print(f"   {name:8s}" + " | ".join(
                                f"<= {t:g}: {cell(r[name], t)}" for t in TARGETS
                            ), flush=True)  # fmt: skip
    write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
