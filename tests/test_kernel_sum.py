"""The approximate backends (kd-tree, cutoff grid): their error never exceeds the bound they
state (atol * sum |a|, or tol in f, plus the dtype's ``rounding_error``); a zero tolerance is the
dense sum."""

import pytest
import torch
from hypothesis import example, given
from hypothesis import strategies as st

from kernel_rl import LaplacianKernel, MaternKernel, RBFKernel, RKHSFunction, SumKernel
from kernel_rl.rkhs.kernel_sum import GridSum, KDTree, dense_kernel_sum, kernel_sum
from kernel_rl.rkhs.kernel_sum.backends import rounding_error

#: kernels by name, each built for the dimension d (the ARD one has a lengthscale per dimension)
KERNELS = {
    "rbf": lambda d: RBFKernel(0.3),
    "laplacian": lambda d: LaplacianKernel(0.4),
    "matern15": lambda d: MaternKernel(0.3, 1.5),
    "matern25": lambda d: MaternKernel(0.2, 2.5),
    "scaled": lambda d: 3.0 * RBFKernel(0.25),
    "ard": lambda d: 2.0 * MaternKernel(torch.linspace(0.15, 0.45, d), 2.5),
}


def points(gen, n, d, layout, dtype):
    if layout == "uniform":
        return torch.rand(n, d, generator=gen, dtype=torch.float64).mul(2).sub(1).to(dtype)
    centres = torch.rand(4, d, generator=gen, dtype=torch.float64) * 2 - 1
    pick = torch.randint(4, (n,), generator=gen)
    return (centres[pick] + 0.03 * torch.randn(n, d, generator=gen, dtype=torch.float64)).to(dtype)


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 3000),
    d=st.integers(1, 6),
    outputs=st.integers(1, 3),
    layout=st.sampled_from(["uniform", "clustered"]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    atol=st.sampled_from([0.0, 1e-6, 1e-4, 1e-2, 0.1]),
    kernel=st.sampled_from(sorted(KERNELS)),
)
def test_tree_error_never_exceeds_the_bound(seed, n, d, outputs, layout, dtype, atol, kernel):
    gen = torch.Generator().manual_seed(seed)
    k = KERNELS[kernel](d)
    c = points(gen, n, d, layout, dtype)
    a = torch.randn(n, outputs, generator=gen, dtype=torch.float64).to(dtype)
    q = points(gen, 200, d, layout, dtype)
    exact = dense_kernel_sum(k.double(), c.double(), a.double(), q.double())
    tree = KDTree(k, c, a, leaf_size=8)(q, atol)
    assert tree.dtype == dtype and tree.shape == (200, outputs)
    bound = atol * a.double().abs().sum(0) + rounding_error(k, c, a, q)
    err = (tree.double() - exact).abs().max(0).values
    assert (err <= bound).all(), (err, bound)


@pytest.mark.parametrize("kernel", sorted(KERNELS))
def test_atol_zero_equals_dense(kernel):
    k = KERNELS[kernel](3).double()
    c, a, q = (
        torch.randn(2000, 3, dtype=torch.float64),
        torch.randn(2000, 2, dtype=torch.float64),
        torch.randn(100, 3, dtype=torch.float64),
    )
    torch.testing.assert_close(
        KDTree(k, c, a)(q, 0.0), dense_kernel_sum(k, c, a, q), atol=1e-10, rtol=0
    )


def test_empty_and_one_centre():
    k = RBFKernel(0.5)
    q = torch.randn(7, 2)
    assert (KDTree(k, torch.zeros(0, 2), torch.zeros(0, 1))(q, 1e-3) == 0).all()
    c, a = torch.tensor([[0.1, -0.2]]), torch.tensor([[2.0]])
    torch.testing.assert_close(
        KDTree(k, c, a)(q, 0.0), dense_kernel_sum(k, c, a, q), atol=1e-6, rtol=0
    )


def test_duplicate_centres_and_tiny_leaves():
    k = LaplacianKernel(0.3).double()
    c = torch.zeros(500, 2, dtype=torch.float64)
    a = torch.randn(500, 1, dtype=torch.float64)
    q = torch.randn(10, 2, dtype=torch.float64)
    torch.testing.assert_close(
        KDTree(k, c, a, leaf_size=1)(q, 0.0), dense_kernel_sum(k, c, a, q), atol=1e-10, rtol=0
    )


def test_function_backends_and_rebuild_on_change():
    f = RKHSFunction(
        RBFKernel(0.2), 2, 1, capacity=50_000, backend="tree", atol=1e-6, dtype=torch.float64
    )
    c, a = torch.rand(30_000, 2, dtype=torch.float64), torch.randn(30_000, 1, dtype=torch.float64)
    f.add_(c, a)
    q = torch.rand(50, 2, dtype=torch.float64)
    exact = dense_kernel_sum(f.kernel, c, a, q)
    bound = 1e-6 * a.abs().sum() + 1e-12
    assert (f(q) - exact).abs().max() <= bound
    f.coefficients.mul_(0.5)  # a write behind the function's back: the tree is rebuilt
    assert (f(q) - 0.5 * exact).abs().max() <= 0.5 * bound
    f.add_(
        torch.tensor([[0.5, 0.5]], dtype=torch.float64), torch.tensor([[10.0]], dtype=torch.float64)
    )
    after = dense_kernel_sum(f.kernel, f.active_centres, f.active_coefficients, q)
    assert (f(q) - after).abs().max() <= 1e-6 * f.active_coefficients.abs().sum() + 1e-12
    g = RKHSFunction(
        RBFKernel(0.2), 2, 1, capacity=50_000, backend="tree", atol=1e-6, dtype=torch.float64
    )
    g(q)
    g.load_state_dict(f.state_dict())  # a load changes the terms too
    torch.testing.assert_close(g(q), f(q))


def test_auto_picks_and_says_which():
    f = RKHSFunction(RBFKernel(0.1), 2, 1, capacity=40_000, backend="auto", atol=1e-4)
    f.add_(torch.rand(10, 2), torch.randn(10, 1))
    f(torch.rand(5, 2))
    assert f.last_backend == "dense" and "last: dense" in repr(f)
    f.add_(torch.rand(30_000, 2), torch.randn(30_000, 1))
    f(torch.rand(5000, 2))
    assert f.last_backend == "grid" and "last: grid" in repr(f)
    exact = RKHSFunction(RBFKernel(0.1), 2, 1, capacity=40_000)
    exact.load_state_dict(f.state_dict())
    q = torch.rand(5000, 2)
    assert (f(q) - exact(q)).abs().max() <= 1e-4 * f.active_coefficients.abs().sum() + 1e-3
    g = RKHSFunction(RBFKernel(0.1), 2, 1, capacity=40_000, backend="auto")  # no tolerance
    g.load_state_dict(f.state_dict())
    g(q)
    assert g.last_backend == "dense"


def test_tree_rejects_what_it_cannot_bound():
    with pytest.raises(ValueError, match="stationary"):
        RKHSFunction(SumKernel(RBFKernel(0.1), RBFKernel(1.0)), 2, 1, backend="tree")
    with pytest.raises(ValueError, match="backend"):
        RKHSFunction(RBFKernel(0.1), 2, 1, backend="kdtree")
    with pytest.raises(ValueError, match="atol"):
        RKHSFunction(RBFKernel(0.1), 2, 1, backend="tree", atol=-1.0)


def test_inner_products_are_exact_whatever_the_backend():
    c, a = torch.rand(2000, 2, dtype=torch.float64), torch.randn(2000, 1, dtype=torch.float64)
    exact = RKHSFunction(RBFKernel(0.2), 2, 1, capacity=2000, dtype=torch.float64).add_(c, a)
    tree = RKHSFunction(
        RBFKernel(0.2), 2, 1, capacity=2000, backend="tree", atol=0.1, dtype=torch.float64
    )
    tree.add_(c, a)
    torch.testing.assert_close(tree.norm(), exact.norm(), atol=1e-10, rtol=0)


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 3000),
    d=st.integers(1, 6),
    outputs=st.integers(1, 3),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    tol=st.sampled_from([0.0, 1e-6, 1e-3, 0.1, 1.0, 10.0]),
    kernel=st.sampled_from(sorted(KERNELS)),
    backend=st.sampled_from(["tree", "grid"]),
)
# found by the random profile: float32 rounding of a scaled kernel's dense sum (tol = 0)
@example(seed=0, n=1, d=1, outputs=1, dtype=torch.float32, tol=0.0, kernel="scaled", backend="grid")
def test_tol_in_f_units_is_never_exceeded(seed, n, d, outputs, dtype, tol, kernel, backend):
    """Signed weights on clustered centres (queries also in the gaps and outside the box):
    |f_approx - f| <= tol + rounding for every query and output, on every kernel and d the
    backend serves."""
    if backend == "grid" and d > 3:
        d = 1 + d % 3  # the grid serves d <= 3 (refusing more is tested below)
    gen = torch.Generator().manual_seed(seed)
    k = KERNELS[kernel](d)
    c = points(gen, n, d, "clustered", dtype)
    a = torch.randn(n, outputs, generator=gen, dtype=torch.float64).to(dtype)
    q = torch.cat(
        [points(gen, 150, d, "clustered", dtype), points(gen, 50, d, "uniform", dtype) * 2]
    )
    exact = dense_kernel_sum(k.double(), c.double(), a.double(), q.double())
    approx = kernel_sum(k, c, a, q, backend=backend, tol=tol)
    assert approx.dtype == dtype and approx.shape == (200, outputs)
    bound = tol + rounding_error(k, c, a, q)
    err = (approx.double() - exact).abs().max(0).values
    assert (err <= bound).all(), (err, bound)


@pytest.mark.parametrize("kernel", sorted(KERNELS))
@pytest.mark.parametrize("d", [1, 2, 3])
def test_grid_tol_zero_equals_dense(kernel, d):
    k = KERNELS[kernel](d).double()
    gen = torch.Generator().manual_seed(d)
    c = points(gen, 2000, d, "clustered", torch.float64)
    a, q = (
        torch.randn(2000, 2, generator=gen, dtype=torch.float64),
        torch.randn(100, d, generator=gen, dtype=torch.float64),
    )
    torch.testing.assert_close(
        GridSum(k, c, a, 0.0)(q), dense_kernel_sum(k, c, a, q), atol=1e-10, rtol=0
    )


def test_grid_cutoff_follows_the_tolerance():
    """A larger tol gives a smaller radius and a larger (still bounded) error; far queries get
    0 from a grid whose radius they are outside, as every term there is below tol."""
    gen = torch.Generator().manual_seed(0)
    c, a = (
        torch.rand(5000, 2, generator=gen, dtype=torch.float64),
        torch.randn(5000, 1, generator=gen, dtype=torch.float64),
    )
    q = torch.rand(300, 2, generator=gen, dtype=torch.float64)
    k = RBFKernel(0.05).double()
    exact = dense_kernel_sum(k, c, a, q)
    grids = [GridSum(k, c, a, tol) for tol in (1e-8, 1e-2, 10.0)]
    radii = [g.radius for g in grids]
    assert radii == sorted(radii, reverse=True) and radii[-1] > 0
    errors = [float((g(q) - exact).abs().max()) for g in grids]
    assert errors[0] <= 1e-8 and errors[-1] <= 10.0 and errors[0] < errors[-1]
    far = torch.full((3, 2), 5.0, dtype=torch.float64)
    assert grids[1](far).abs().max() == 0 and dense_kernel_sum(k, c, a, far).abs().max() <= 1e-2


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 3000),
    m=st.integers(1, 400),
    d=st.integers(1, 3),
    kernel=st.sampled_from(sorted(KERNELS)),
    cells=st.integers(1, 5),
    spread=st.sampled_from([0.05, 1.0, 4.0]),
)
def test_grid_sums_exactly_the_terms_above_its_threshold_at_every_rung(
    seed, n, d, m, kernel, cells, spread
):
    """At any tolerance (``at``) the grid gives the sum of the terms with k(c_i, y) >= tol /
    sum|a| (the dense sum masked there), whatever the tile its call chooses (sparse or dense
    queries, inside and outside the centres' box), and ``partial_sums`` gives every rung's in
    one pass; the centres per tile's box (which choose the tile) are the brute-force counts."""
    gen = torch.Generator().manual_seed(seed)
    k = KERNELS[kernel](d).double()
    c = points(gen, n, d, "clustered", torch.float64)
    a = torch.randn(n, 2, generator=gen, dtype=torch.float64)
    q = points(gen, m, d, "uniform", torch.float64) * spread
    total = float(a.abs().sum(0).max())
    tols = [total * 0.3, total * 1e-2, total * 1e-4, total * 1e-7]
    grid = GridSum(k, c, a, tols[-1], cells_per_radius=cells)
    partial = grid.partial_sums(q, tols)
    for t, row in zip(tols, partial, strict=True):
        masked = dense_kernel_sum(k, c, a, q, threshold=t / total)
        torch.testing.assert_close(grid.at(t)(q), masked, atol=1e-9, rtol=0)
        torch.testing.assert_close(row, masked, atol=1e-9, rtol=0)
    cell = grid._cells(c / grid.scale)
    corner = grid._cells(q / grid.scale)
    for t in (1, 3):
        lo = (corner // t) * t - grid.reach  # the tile's box of cells, inclusive
        near = (cell[None] >= lo[:, None]) & (cell[None] <= lo[:, None] + t - 1 + 2 * grid.reach)
        brute = near.all(-1).sum(1)
        assert torch.equal(grid._box((corner // t) * t, t), brute)


def test_tolerances_are_validated():
    with pytest.raises(ValueError, match="not both"):
        RKHSFunction(RBFKernel(0.1), 2, 1, backend="grid", atol=1e-4, tol=1e-3)
    with pytest.raises(ValueError, match="tol"):
        RKHSFunction(RBFKernel(0.1), 2, 1, backend="grid", tol=float("nan"))
    with pytest.raises(ValueError, match="d <= 3"):
        RKHSFunction(RBFKernel(0.1), 4, 1, backend="grid", tol=1e-3)
    with pytest.raises(ValueError, match="d <= 3"):
        GridSum(RBFKernel(0.1), torch.rand(10, 4), torch.randn(10, 1), 1e-3)
    with pytest.raises(ValueError, match="stationary"):
        RKHSFunction(SumKernel(RBFKernel(0.1), RBFKernel(1.0)), 2, 1, backend="grid")
    f = RKHSFunction(RBFKernel(0.1), 2, 1, backend="grid", tol=1e-3)
    assert "tol=0.001" in repr(f) and f(torch.rand(4, 2)).abs().max() == 0  # empty: 0


def test_rounding_error_is_the_documented_formula():
    """eps * (N + 4 (d + 4) (1 + R^2)) * s * sum_i |a_ij|, R over centres and queries."""
    c = torch.tensor([[0.3, 0.0], [-0.15, 0.0]])
    a = torch.tensor([[2.0, -1.0], [-1.0, 0.5]])
    q = torch.tensor([[0.0, 0.6]])  # |q / 0.3|^2 = 4, the largest
    k = 2.0 * RBFKernel(0.3)
    eps = torch.finfo(torch.float32).eps
    expected = eps * (2 + 4 * 6 * (1 + 4)) * 2.0 * torch.tensor([3.0, 1.5], dtype=torch.float64)
    torch.testing.assert_close(rounding_error(k, c, a, q), expected)
    f64 = rounding_error(k, c.double(), a.double(), q.double())
    assert (f64 < 1e-12).all() and f64.dtype == torch.float64
    with pytest.raises(ValueError, match="compiled radial profile"):
        rounding_error(SumKernel(RBFKernel(0.1), RBFKernel(1.0)), c, a, q)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c, a, q: (c, a.index_fill(0, torch.tensor([3]), float("nan")), q), "finite"),
        (lambda c, a, q: (c, a, q.index_fill(0, torch.tensor([0]), float("inf"))), "finite"),
        (lambda c, a, q: (c, a[:-1], q), r"\[N, d\], \[N, A\]"),
        (lambda c, a, q: (c, a, q[:, :1]), r"\[M, d\]"),
        (lambda c, a, q: (c, a.double(), q), "one dtype"),
        (lambda c, a, q: (c.long(), a, q), "floating"),
    ],
)
@pytest.mark.parametrize("backend", ["dense", "grid", "tree"])
def test_kernel_sum_refuses_bad_inputs(change, message, backend):
    c, a, q = torch.rand(50, 2), torch.randn(50, 1), torch.rand(5, 2)
    with pytest.raises(ValueError, match=message):
        kernel_sum(
            RBFKernel(0.2), *change(c, a, q), backend=backend, tol=1e-3 * (backend != "dense")
        )


# ---------------------------------------------------------------- an accuracy, not a tolerance
def _clustered_signed(seed: int, n: int, m: int, dtype=torch.float64):
    """Centres in 20 Gaussian clusters of width 0.15 in [-1, 1]^2 with signed coefficients
    (f cancels: the per-query bound is far above the achieved error), uniform queries."""
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(20, 2, generator=g, dtype=dtype) * 2 - 1
    centres = means[torch.randint(20, (n,), generator=g)]
    centres = centres + 0.15 * torch.randn(n, 2, generator=g, dtype=dtype)
    coefficients = torch.randn(n, 1, generator=g, dtype=dtype)
    queries = torch.rand(m, 2, generator=g, dtype=dtype) * 2 - 1
    return centres, coefficients, queries


def _rel_rms(x, ref):
    return float((x - ref).pow(2).mean().sqrt() / ref.pow(2).mean().sqrt())


@pytest.mark.parametrize("backend", ["grid", "tree"])
@pytest.mark.parametrize("rtol", [1e-2, 1e-3])
def test_rtol_meets_the_asked_relative_rms_error_and_is_looser_than_the_bound(backend, rtol):
    """kernel_sum(rtol=...) achieves the relative RMS error asked for on all the queries (not
    only the probes), at a tolerance looser than the bound's rtol * RMS(f), with one index."""
    from kernel_rl.rkhs.kernel_sum.accuracy import MAX_PROBES, PROBES, tolerance_for
    from kernel_rl.rkhs.kernel_sum.backends import BACKENDS

    kernel = RBFKernel(0.05).double()
    centres, coefficients, queries = _clustered_signed(0, 20_000, 2000)
    exact = dense_kernel_sum(kernel, centres, coefficients, queries)
    fast = kernel_sum(kernel, centres, coefficients, queries, backend=backend, rtol=rtol)
    assert _rel_rms(fast, exact) <= rtol
    built = []

    def index(t):
        built.append(t)
        return BACKENDS.get(backend).ladder(kernel, centres, coefficients, t, 1 << 20)

    met = tolerance_for(kernel, centres, coefficients, queries, rtol, index)
    assert built == [met.bound_tol] and met.tol > met.bound_tol
    assert met.error <= rtol and PROBES <= met.probes <= MAX_PROBES
    assert _rel_rms(met.built(queries), exact) <= rtol


@given(n=st.integers(1, 200), m=st.integers(1, 128), seed=st.integers(0, 10_000),
       rtol=st.sampled_from([1e-1, 1e-3, 1e-6]))  # fmt: skip
def test_rtol_is_met_on_every_query_when_the_probes_are_all_of_them(n, m, seed, rtol):
    """With at most MAX_PROBES (128) queries the probes are all of them: the achieved relative RMS error is
    within rtol (float64: rounding far below it), whatever the data."""
    kernel = RBFKernel(0.2).double()
    centres, coefficients, queries = _clustered_signed(seed, n, m)
    exact = dense_kernel_sum(kernel, centres, coefficients, queries)
    fast = kernel_sum(kernel, centres, coefficients, queries, backend="grid", rtol=rtol)
    if float(exact.abs().max()) > 0:
        assert _rel_rms(fast, exact) <= rtol * (1 + 1e-9) + 1e-12


def _adversarial(layout: str, seed: int, n: int, m: int):
    """Data built against the probes' estimate (float64, d = 2): ``pairs``: each centre twice
    with opposite coefficients, a hair apart (f is a small residue of large cancelling terms);
    ``far``: 9 in 10 queries far from every centre (f and its error live in the other tenth);
    ``spikes``: a few heavy coefficients among many light ones (the error is heavy-tailed)."""
    g = torch.Generator().manual_seed(seed)
    c, a, q = _clustered_signed(seed, n, m)
    if layout == "pairs":
        c = torch.cat([c, c + 1e-3 * torch.randn(c.shape, generator=g, dtype=c.dtype)])
        a = torch.cat([a, -a])
    elif layout == "far":
        far = torch.rand(m, generator=g) < 0.9
        q[far] += 10.0
    elif layout == "spikes":
        a[torch.randperm(n, generator=g)[: max(1, n // 200)]] *= 100.0
    return c, a, q


@given(seed=st.integers(0, 10_000), layout=st.sampled_from(["pairs", "far", "spikes"]),
       m=st.integers(129, 1500), rtol=st.sampled_from([1e-1, 1e-2, 1e-3]),
       backend=st.sampled_from(["grid", "tree"]))  # fmt: skip
def test_rtol_is_met_on_adversarial_data(seed, layout, m, rtol, backend):
    """More queries than probes, on data built against the estimate: the relative RMS error over
    all the queries is within 1.25 rtol (the probes estimate it, at SPREAD standard errors: with
    9 in 10 queries far from every centre, a few unprobed queries carry much of f)."""
    kernel = RBFKernel(0.1).double()
    centres, coefficients, queries = _adversarial(layout, seed, 3000, m)
    exact = dense_kernel_sum(kernel, centres, coefficients, queries)
    fast = kernel_sum(kernel, centres, coefficients, queries, backend=backend, rtol=rtol)
    if float(exact.abs().max()) > 0:
        assert _rel_rms(fast, exact) <= 1.25 * rtol


def test_rtol_edge_cases_and_bad_input():
    kernel = RBFKernel(0.2).double()
    centres, coefficients, queries = _clustered_signed(1, 50, 10)
    zero = kernel_sum(kernel, centres, 0 * coefficients, queries, backend="grid", rtol=1e-3)
    assert torch.equal(zero, torch.zeros_like(zero))
    exact = kernel_sum(kernel, centres, coefficients, queries, backend="dense", rtol=1e-3)
    torch.testing.assert_close(exact, dense_kernel_sum(kernel, centres, coefficients, queries))
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rtol"):
            kernel_sum(kernel, centres, coefficients, queries, backend="grid", rtol=bad)
    with pytest.raises(ValueError, match="one of atol, tol and rtol"):
        kernel_sum(kernel, centres, coefficients, queries, backend="grid", tol=1e-3, rtol=1e-3)


def test_a_function_with_rtol_meets_it_and_keeps_its_index_until_the_terms_change(tmp_path):
    """RKHSFunction(rtol=...): f's relative RMS error on the queries is within rtol, the index
    chosen on the first queries serves the next ones until f changes; the policy file keeps
    rtol (policy.rtol)."""
    from kernel_rl import load_policy, policy_of, save_policy
    from kernel_rl.policy import ActionSpace, make_kernel_actor

    kernel = RBFKernel(0.05).double()
    centres, coefficients, queries = _clustered_signed(0, 20_000, 2000)
    exact = dense_kernel_sum(kernel, centres, coefficients, queries)
    f = RKHSFunction(kernel, 2, 1, capacity=20_000, dtype=torch.float64, backend="grid", rtol=1e-3)
    f.assign_(centres, coefficients)
    assert _rel_rms(f(queries), exact) <= 1e-3 and f.last_backend == "grid"
    index = f._index
    f(queries[:10])
    assert f._index is index  # the same terms: the same index
    f.assign_(centres, 2 * coefficients)
    assert _rel_rms(f(queries), 2 * exact) <= 1e-3 and f._index is not index
    with pytest.raises(ValueError, match="one of atol, tol and rtol"):
        RKHSFunction(kernel, 2, backend="grid", atol=1e-4, rtol=1e-3)
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="rtol"):
            RKHSFunction(kernel, 2, backend="grid", rtol=bad)
    actor = make_kernel_actor(
        ActionSpace("categorical", 2), 2, kernel, capacity=8, backend="grid", rtol=1e-3
    )
    save_policy(actor, tmp_path / "p.pt")
    assert policy_of(load_policy(tmp_path / "p.pt")).function.rtol == 1e-3
