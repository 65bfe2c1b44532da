import math
import subprocess
import sys

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from kernel_rl import LaplacianKernel, MaternKernel, RBFKernel, RKHSFunction


def make(n, d=2, a=2, kernel=None, capacity=None, dtype=torch.float64, block=1 << 22):
    f = RKHSFunction(
        kernel or RBFKernel(0.5), d, a, capacity=capacity or max(n, 1), block=block, dtype=dtype
    )
    if n:
        f.add_(torch.randn(n, d, dtype=dtype), torch.randn(n, a, dtype=dtype))
    return f


def naive_eval(f, y):
    out = torch.zeros(len(y), f.output_dim, dtype=torch.float64)
    for j in range(len(y)):
        for i in range(f.num_kernels):
            k = f.kernel(f.centres[i : i + 1], y[j : j + 1])[0, 0]
            out[j] += f.coefficients[i] * k
    return out


@pytest.mark.parametrize("kernel", [RBFKernel(0.5), LaplacianKernel(0.7), MaternKernel(0.4, 1.5)])
@pytest.mark.parametrize("block", [1, 7, 64, 1 << 22])
def test_chunked_equals_double_loop(kernel, block):
    f = make(23, d=3, kernel=kernel.double(), block=block)
    y = torch.randn(11, 3, dtype=torch.float64)
    torch.testing.assert_close(f(y), naive_eval(f, y), atol=1e-10, rtol=0)


def test_batched_shape_and_empty():
    f = make(0)
    y = torch.randn(4, 5, 2, dtype=torch.float64)
    assert f(y).shape == (4, 5, 2) and (f(y) == 0).all()
    assert f.norm() == 0
    f.add_(torch.zeros(1, 2), torch.ones(1, 2))
    assert f(y).shape == (4, 5, 2)


def rbf(x, y, h=0.5):
    return math.exp(-sum((xi - yi) ** 2 for xi, yi in zip(x, y, strict=True)) / (2 * h * h))


@given(n=st.integers(1, 15), seed=st.integers(0, 10_000))
def test_reproducing_property(n, seed):
    """<f, k(x, .) e_i> = f_i(x), both against the kernel formula summed by hand."""
    torch.manual_seed(seed)
    f = make(n)
    x = torch.randn(1, 2, dtype=torch.float64)
    c, a = f.active_centres.tolist(), f.active_coefficients.tolist()
    by_hand = [sum(a[j][i] * rbf(c[j], x[0].tolist()) for j in range(n)) for i in range(2)]
    for i in range(2):
        kx = make(0, capacity=1).add_(x, torch.eye(2, dtype=torch.float64)[i : i + 1])
        assert float(f.inner(kx)) == pytest.approx(by_hand[i], rel=1e-10, abs=1e-12)
        assert float(f(x)[0, i]) == pytest.approx(by_hand[i], rel=1e-10, abs=1e-12)


@given(n=st.integers(1, 12), seed=st.integers(0, 10_000))
def test_norm_is_double_sum(n, seed):
    torch.manual_seed(seed)
    f = make(n)
    c, a = f.active_centres, f.active_coefficients
    double = sum(
        float(a[i] @ a[j]) * float(f.kernel(c[i : i + 1], c[j : j + 1]))
        for i in range(n)
        for j in range(n)
    )
    K = f.kernel(c, c)
    torch.testing.assert_close(f.norm() ** 2, torch.trace(a.T @ K @ a))
    assert abs(float(f.norm() ** 2) - double) < 1e-9 * max(1, abs(double))


def test_inner_is_bilinear_and_symmetric():
    f, g = make(6), make(9)
    torch.testing.assert_close(f.inner(g), g.inner(f))
    h = make(0, capacity=15).copy_(f)
    h.add_(g.active_centres, g.active_coefficients)
    torch.testing.assert_close(h.norm() ** 2, f.norm() ** 2 + 2 * f.inner(g) + g.norm() ** 2)


def test_add_assign_in_place():
    f = make(5, capacity=20)
    ptr = f.centres.data_ptr(), f.coefficients.data_ptr()
    y = torch.randn(3, 2, dtype=torch.float64)
    before = f(y)
    new_c, new_a = torch.randn(4, 2, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
    f.add_(new_c, new_a)
    torch.testing.assert_close(f(y), before + f.kernel(y, new_c) @ new_a)
    f.add_(torch.randn(4, 2, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64))
    assert f.num_kernels == 13 and f.capacity == 20
    f.assign_(torch.randn(2, 2), torch.randn(2, 2))
    assert f.num_kernels == 2
    assert (f.centres.data_ptr(), f.coefficients.data_ptr()) == ptr


def test_capacity_and_bad_terms_raise():
    f = make(3, capacity=4)
    with pytest.raises(ValueError, match="capacity"):
        f.add_(torch.randn(2, 2), torch.randn(2, 2))
    with pytest.raises(ValueError, match="centres"):
        f.add_(torch.randn(1, 3), torch.randn(1, 2))
    with pytest.raises(ValueError, match="coefficients"):
        f.add_(torch.randn(1, 2), torch.randn(1, 3))
    with pytest.raises(ValueError, match="finite"):
        f.add_(torch.full((1, 2), float("nan")), torch.randn(1, 2))
    with pytest.raises(ValueError, match="last dimension"):
        f(torch.randn(3, 5))
    with pytest.raises(ValueError, match="capacity"):
        RKHSFunction(RBFKernel(1.0), 2, 1, capacity=0)
    with pytest.raises(ValueError, match="input_dim"):
        RKHSFunction(RBFKernel([1.0, 1.0, 1.0]), 2, 1)


def test_state_dict_round_trip():
    f = make(7, capacity=10)
    g = make(0, capacity=10)
    g.load_state_dict(f.state_dict())
    y = torch.randn(5, 2, dtype=torch.float64)
    assert g.num_kernels == 7
    torch.testing.assert_close(g(y), f(y))


@pytest.mark.gpu
def test_cuda_matches_cpu():
    f = make(50, capacity=64)
    g = make(0, capacity=64).cuda()
    g.load_state_dict(f.state_dict())
    y = torch.randn(20, 2, dtype=torch.float64)
    torch.testing.assert_close(g(y.cuda()).cpu(), f(y))
    torch.testing.assert_close(g.norm().cpu(), f.norm())


MEMORY_SCRIPT = """
import resource, torch
from kernel_rl import RBFKernel, RKHSFunction
f = RKHSFunction(RBFKernel(0.1), 2, 1, capacity=100_000)
f.add_(torch.rand(100_000, 2) * 2 - 1, torch.randn(100_000, 1))
q = torch.rand(10_000, 2) * 2 - 1
f(q[:10])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out = f(q)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
assert out.shape == (10_000, 1)
print((after - before) / 1024)
"""


def test_large_evaluation_memory_bounded():
    """1e5 centres x 1e4 queries (d=2, float32): less than 1 GiB of extra peak memory."""
    out = subprocess.run(
        [sys.executable, "-c", MEMORY_SCRIPT], capture_output=True, text=True, check=True
    )
    extra_mib = float(out.stdout.strip().splitlines()[-1])
    assert extra_mib < 1024, f"evaluation took {extra_mib:.0f} MiB extra"


def test_float64_function_is_float64_accurate():
    """Kernel parameters follow the function's dtype: a float64 sum matches a float64 double loop."""
    import numpy as np

    gen = torch.Generator().manual_seed(0)
    c = torch.rand(50, 2, generator=gen, dtype=torch.float64)
    a = torch.randn(50, 1, generator=gen, dtype=torch.float64)
    y = torch.rand(20, 2, generator=gen, dtype=torch.float64)
    f = RKHSFunction(RBFKernel(0.1), 2, 1, capacity=50, dtype=torch.float64).add_(c, a)
    cn, an, yn = c.numpy(), a.numpy()[:, 0], y.numpy()
    ref = np.array(
        [
            sum(an[i] * np.exp(-np.sum((cn[i] - yn[j]) ** 2) / (2 * 0.1**2)) for i in range(50))
            for j in range(20)
        ]
    )
    np.testing.assert_allclose(f(y)[:, 0].numpy(), ref, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- the design of an update
def _design_data(seed: int, n: int, b: int, d: int = 2):
    g = torch.Generator().manual_seed(seed)
    samples = torch.rand(n, d, generator=g, dtype=torch.float64) * 2 - 1
    basis = torch.rand(b, d, generator=g, dtype=torch.float64) * 2 - 1
    return samples, basis, g


@given(n=st.integers(1, 60), b=st.integers(1, 12), a=st.integers(1, 3),
       seed=st.integers(0, 10_000), block=st.sampled_from([1, 7, 1 << 20]))  # fmt: skip
def test_design_products_are_the_dense_ones_held_or_streamed(n, b, a, seed, block):
    """Phi^T b, Phi alpha and Phi^T W Phi of a held float32 and a streamed float64 design are
    the products of the dense float64 Phi, whatever the block size."""
    from kernel_rl.rkhs.design import Design

    samples, basis, g = _design_data(seed, n, b)
    kernel = RBFKernel(0.4).double()
    phi = kernel.gram(samples, basis)
    coef = torch.randn(n, a, generator=g, dtype=torch.float64)
    alpha = torch.randn(b, a, generator=g, dtype=torch.float64)
    w = torch.rand(n, a, a, generator=g, dtype=torch.float64)
    w = w @ w.transpose(1, 2)  # positive semi-definite per step
    ref_gram = torch.einsum("nb,nij,nc->bicj", phi, w, phi)
    for hold, products, tol in ((False, torch.float64, 1e-10), (True, torch.float32, 1e-5)):
        design = Design(kernel, samples, basis, hold=hold, block=block, products=products)
        for _ in range(2):  # a held design's second pass reads what the first stored
            torch.testing.assert_close(design.cross(coef), phi.T @ coef, atol=tol, rtol=tol)
            torch.testing.assert_close(design.apply(alpha), phi @ alpha, atol=tol, rtol=tol)
            torch.testing.assert_close(design.gram(w), ref_gram, atol=tol, rtol=tol)
            cross, gram = design.moments(coef, w)  # both in one pass
            torch.testing.assert_close(cross, phi.T @ coef, atol=tol, rtol=tol)
            torch.testing.assert_close(gram, ref_gram, atol=tol, rtol=tol)
            normal, fitted = design.normal(alpha)  # Phi^T Phi alpha and Phi alpha, one pass
            torch.testing.assert_close(fitted, phi @ alpha, atol=tol, rtol=tol)
            torch.testing.assert_close(normal, phi.T @ (phi @ alpha), atol=tol, rtol=tol)
        torch.testing.assert_close(
            design.gram()[:, 0, :, 0], phi.T @ phi, atol=tol, rtol=tol
        )  # unit weights
        scalar = design.gram(w[:, 0, 0])  # one weight per step: [B, 1, B, 1]
        torch.testing.assert_close(
            scalar[:, 0, :, 0], phi.T @ (w[:, 0, 0, None] * phi), atol=tol, rtol=tol
        )
        torch.testing.assert_close(design.gram(w[:, :1, :1]), scalar)  # [N, 1, 1]: the same
        signed = w[:, 0, 0] - 0.5  # weights of both signs: no square root, still symmetric
        torch.testing.assert_close(
            design.gram(signed)[:, 0, :, 0], phi.T @ (signed[:, None] * phi), atol=tol, rtol=tol
        )


def test_design_rows_matches_and_bad_shapes():
    from kernel_rl.rkhs.design import Design

    samples, basis, _ = _design_data(0, 50, 6)
    kernel = RBFKernel(0.3).double()
    design = Design(kernel, samples, basis, hold=True, products=torch.float32)
    index = torch.tensor([3, 0, 49, 7])
    sub = design.rows(index)
    torch.testing.assert_close(
        sub.apply(torch.ones(6, 1)), kernel.gram(samples[index], basis).sum(1, keepdim=True),
        atol=1e-6, rtol=1e-6,
    )  # fmt: skip
    assert design.matches(RBFKernel(0.3), samples.float())  # float32 rounding of the same points
    assert not design.matches(RBFKernel(0.31), samples)
    assert not design.matches(LaplacianKernel(0.3), samples)
    assert not design.matches(kernel, samples + 1e-3)
    assert not design.matches(kernel, samples[:-1])
    with pytest.raises(ValueError, match="share d"):
        Design(kernel, samples, basis[:, :1])


def test_design_float32_gram_is_within_1e_5_of_float64_at_scale():
    """At a real update's scale (N = 20,000 steps, B = 400, lengthscale 0.1) the held design's
    float32 block products, summed in float64, move the Gram by < 1e-5 relative."""
    from kernel_rl.rkhs.design import Design

    samples, basis, g = _design_data(1, 20_000, 400)
    kernel = RBFKernel(0.1).double()
    w = torch.rand(20_000, generator=g, dtype=torch.float64)
    exact = Design(kernel, samples, basis, hold=False, products=torch.float64)
    phi = torch.cat([p for _, p in exact.blocks()])
    ref = phi.T @ (w[:, None] * phi)
    held = Design(kernel, samples, basis, hold=True, products=torch.float32).gram(w)[:, 0, :, 0]
    assert float((held - ref).norm() / ref.norm()) < 1e-5


def test_design_float32_factors_are_floored_so_no_product_is_denormal():
    """On more than one CPU thread safe32 zeroes every |value| < 2^-63, so a product of two
    factors is 0 or normal (a denormal costs 30x on a thread whose denormals
    torch.set_flush_denormal did not reach); a held Phi holds such factors; float16 is refused."""
    from kernel_rl.rkhs.design import FLOOR, Design, safe32

    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the floor is for threads that torch.set_flush_denormal misses
    try:
        x = torch.tensor([1e-30, -1e-25, 2.0**-64, 2.0**-62, 0.5, -3.0], dtype=torch.float64)
        y = safe32(x)
        # a nonnegative kernel's values: one threshold, the same values as the signed floor
        values = torch.linspace(0, 100, 10_001, dtype=torch.float64).neg_().exp_()
        values = torch.cat([values, torch.tensor([FLOOR, 0.0], dtype=torch.float64)])
        assert torch.equal(safe32(values, nonnegative=True), safe32(values))
        samples, basis, _ = _design_data(0, 10, 3)
        far = torch.cat([basis, basis + 50.0])  # kernels beyond float32's range at the samples
        held = Design(RBFKernel(0.3), samples, far, hold=True)
        held.gram()
    finally:
        torch.set_num_threads(threads)
    assert y.dtype == torch.float32
    assert y.tolist()[:3] == [0.0, 0.0, 0.0] and y[3] == 2.0**-62 and y[4] == 0.5 and y[5] == -3
    nonzero = y[y != 0].abs()
    assert float((nonzero[:, None] * nonzero[None]).min()) >= torch.finfo(torch.float32).tiny
    phi = held._phi
    assert phi.dtype == torch.float32 and bool(((phi == 0) | (phi.abs() >= FLOOR)).all())
    assert bool((phi > 0).any()) and bool((phi == 0).any())  # both kinds of entry were there
    with pytest.raises(ValueError, match="products"):
        Design(RBFKernel(0.3), samples, basis, products=torch.float16)


# ---------------------------------------------------------------- ridge regression in a basis
def _ridge_problem(seed: int, n: int, b: int, duplicates: bool = False, lengthscale=0.4):
    """Samples, targets and a design (held, float32 entries): with ``duplicates``, a third of
    the samples are one point and the basis repeats samples (a trajectory's shared start)."""
    from kernel_rl.rkhs.design import Design

    samples, _, g = _design_data(seed, n, 1)
    if duplicates:
        samples[: n // 3] = samples[0]
    basis = samples[torch.randperm(n, generator=g)[:b]]
    y = torch.sin(3 * samples[:, :1]) * samples[:, 1:] + 0.1 * torch.randn(
        n, 1, generator=g, dtype=torch.float64
    )
    kernel = RBFKernel(lengthscale).double()
    return Design(kernel, samples, basis, hold=True), kernel.gram(basis, basis), y, g


def _exact_ridge(design, k_bb, ridge, y):
    """The minimiser of ||Phi alpha - y||^2 / N + ridge alpha^T K alpha (on the held entries),
    by an eigendecomposition (a pseudo-inverse where A is singular) and its objective."""
    n = design.shape[0]
    phi = _dense(design)
    a = phi.T @ phi / n + ridge * k_bb
    vals, vecs = torch.linalg.eigh(a)
    keep = vals > vals.max() * 1e-14
    alpha = vecs[:, keep] @ ((vecs[:, keep].T @ (phi.T @ y / n)) / vals[keep, None])
    return alpha, _objective(phi, k_bb, ridge, y, alpha)


def _dense(design):
    """The design's held entries as one float64 matrix."""
    return torch.cat([p for _, p in design.blocks()]).double()


def _objective(phi, k_bb, ridge, y, alpha):
    return float((phi @ alpha - y).square().mean() + ridge * (alpha.T @ k_bb @ alpha))


@given(seed=st.integers(0, 10_000), n=st.integers(40, 400), b=st.integers(2, 30),
       rows=st.integers(5, 200), ridge=st.sampled_from([1e-1, 1e-3, 1e-6]),
       duplicates=st.booleans(), tol=st.sampled_from([1e-2, 1e-3]))  # fmt: skip
def test_sketched_ridge_is_within_its_tolerance_of_the_exact_fit(
    seed, n, b, rows, ridge, duplicates, tol
):
    """CG preconditioned by a sketch of ``rows`` rows stops with an objective within tol^2
    mean(y^2) of the exact minimiser's, so its fitted values are within tol RMS(y) of the exact
    ones in RMS (||Phi e||^2 / N <= e^T A e, the excess objective); for any sketch size, any
    ridge, with repeated samples and basis points."""
    from kernel_rl.rkhs.ridge import SketchedRidge

    design, k_bb, y, g = _ridge_problem(seed, n, b, duplicates)
    solution = SketchedRidge(design, k_bb, ridge, rows, g).solve(y, tol=tol, max_iterations=500)
    assert solution.converged
    phi = _dense(design)
    exact, best = _exact_ridge(design, k_bb, ridge, y)
    excess = _objective(phi, k_bb, ridge, y, solution.alpha) - best
    ms = float(y.square().mean())
    assert excess <= tol**2 * ms * 1.5 + 1e-12 * ms
    torch.testing.assert_close(solution.fitted, phi @ solution.alpha, rtol=1e-9, atol=1e-12)
    if ridge >= 1e-3 and not duplicates:  # well posed: the fitted values themselves agree
        rms = float((phi @ (solution.alpha - exact)).square().mean().sqrt())
        assert rms <= 1.5 * tol * ms**0.5


def test_sketched_ridge_at_scale_beats_the_direct_solve_on_a_near_singular_system():
    """At 20,000 samples of a 400-kernel basis with repeated points (cond(A) ~ 1e12, as on the
    default run's batches) the sketch's fit is as good as the float64 LU solve of the normal
    equations: its objective is at most tol^2 mean(y^2) above that solve's, within a few
    iterations; a full sketch (rows >= N) is the direct solve itself."""
    from kernel_rl.rkhs.ridge import SketchedRidge, ridge_system

    design, k_bb, y, g = _ridge_problem(3, 20_000, 400, duplicates=True, lengthscale=0.1)
    n, ridge, tol = 20_000, 1e-4, 1e-2
    phi = _dense(design)
    system = ridge_system(phi.T @ phi, n, ridge, k_bb)
    direct = torch.linalg.lu_solve(*torch.linalg.lu_factor(system), phi.T @ y / n)
    solution = SketchedRidge(design, k_bb, ridge, 4_000, g).solve(y, tol=tol)
    assert solution.converged and solution.iterations <= 20
    ms = float(y.square().mean())
    excess = _objective(phi, k_bb, ridge, y, solution.alpha) - _objective(
        phi, k_bb, ridge, y, direct
    )
    assert excess <= tol**2 * ms
    full = SketchedRidge(design, k_bb, ridge, n, g).solve(y, tol=tol)
    assert full.iterations == 0
    torch.testing.assert_close(phi @ full.alpha, phi @ direct, rtol=0, atol=1e-6 * ms**0.5)


def test_sketched_ridge_warm_start_and_refusals():
    """A warm start at the solution takes no iteration; a design not held, or no rows, is
    refused; an iteration cap reports converged False."""
    from kernel_rl.rkhs.design import Design
    from kernel_rl.rkhs.ridge import SketchedRidge

    design, k_bb, y, g = _ridge_problem(0, 300, 20)
    ridge = SketchedRidge(design, k_bb, 1e-3, 50, g)
    first = ridge.solve(y, tol=1e-6)
    again = ridge.solve(y, tol=1e-6, start=first.alpha)
    assert first.iterations > 0 and again.iterations == 0 and again.converged
    capped = ridge.solve(y, tol=1e-12, max_iterations=1)
    assert not capped.converged and capped.iterations == 1
    streamed = Design(design.kernel, design.samples, design.basis, hold=False)
    with pytest.raises(ValueError, match="held design"):
        SketchedRidge(streamed, k_bb, 1e-3, 50)
    with pytest.raises(ValueError, match="rows must be >= 1"):
        SketchedRidge(design, k_bb, 1e-3, 0)
