import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from kernel_rl.rkhs.kernels import (
    LaplacianKernel,
    MaternKernel,
    ProductKernel,
    RBFKernel,
    ScaleKernel,
    SumKernel,
    kernel_from_config,
)

KERNELS = {
    "rbf": lambda: RBFKernel(0.7),
    "rbf_ard": lambda: RBFKernel([0.5, 1.5, 1.0]),
    "laplacian": lambda: LaplacianKernel(0.8),
    "matern15": lambda: MaternKernel(0.6, nu=1.5),
    "matern25": lambda: MaternKernel(0.6, nu=2.5),
    "sum": lambda: RBFKernel(0.3) + LaplacianKernel(1.0),
    "product": lambda: RBFKernel(0.5) * MaternKernel(1.0, 1.5),
    "scale": lambda: 2.5 * RBFKernel(0.4),
}


def naive(k, x1, x2):
    """k(x, y) from its textbook formula, one pair at a time."""
    out = torch.empty(len(x1), len(x2), dtype=torch.float64)
    for i, a in enumerate(x1):
        for j, b in enumerate(x2):
            out[i, j] = pointwise(k, a, b)
    return out


def pointwise(k, a, b):
    if isinstance(k, SumKernel):
        return pointwise(k.k1, a, b) + pointwise(k.k2, a, b)
    if isinstance(k, ProductKernel):
        return pointwise(k.k1, a, b) * pointwise(k.k2, a, b)
    if isinstance(k, ScaleKernel):
        return k.outputscale * pointwise(k.base, a, b)
    r = float(torch.linalg.norm((a - b) / k.lengthscale.double()))
    if isinstance(k, RBFKernel):
        return math.exp(-r * r / 2)
    if isinstance(k, LaplacianKernel):
        return math.exp(-r)
    if isinstance(k, MaternKernel):
        s = math.sqrt(3 if k.nu == 1.5 else 5) * r
        return (1 + s) * math.exp(-s) if k.nu == 1.5 else (1 + s + s * s / 3) * math.exp(-s)
    raise TypeError(f"pointwise has no formula for {type(k).__name__}: add one")


points = st.integers(1, 12).flatmap(
    lambda n: st.lists(
        st.lists(st.floats(-3, 3, allow_nan=False), min_size=3, max_size=3), min_size=n, max_size=n
    )
)


@pytest.mark.parametrize("name", KERNELS)
@given(x=points)
def test_gram_symmetric_psd(name, x):
    k = KERNELS[name]().double()
    x = torch.tensor(x, dtype=torch.float64)
    K = k(x, x)
    torch.testing.assert_close(K, K.T, atol=1e-12, rtol=0)
    assert torch.linalg.eigvalsh(K).min() > -1e-8 * len(x)
    torch.testing.assert_close(torch.diagonal(K), k.diag(x), atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", KERNELS)
def test_gram_matches_formula(name):
    k = KERNELS[name]().double()
    x1, x2 = torch.randn(7, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    torch.testing.assert_close(k(x1, x2), naive(k, x1, x2), atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", KERNELS)
def test_config_round_trip(name):
    k = KERNELS[name]()
    x = torch.randn(4, 3)
    torch.testing.assert_close(kernel_from_config(k.config())(x, x), k(x, x))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_input(dtype):
    x = torch.randn(4, 2, dtype=dtype)
    assert RBFKernel(1.0)(x, x).dtype == dtype


@pytest.mark.parametrize(
    "make, param",
    [
        (lambda: RBFKernel(0.0), "lengthscale"),
        (lambda: RBFKernel(-1.0), "lengthscale"),
        (lambda: RBFKernel(float("nan")), "lengthscale"),
        (lambda: LaplacianKernel([[1.0, 2.0]]), "lengthscale"),
        (lambda: MaternKernel(1.0, nu=0.5), "nu"),
        (lambda: ScaleKernel(RBFKernel(1.0), -2.0), "outputscale"),
        (lambda: RBFKernel([1.0, 2.0]) + RBFKernel([1.0, 2.0, 3.0]), "d"),
        (lambda: RBFKernel([1.0, 2.0])(torch.zeros(3, 3), torch.zeros(3, 3)), "d="),
        (lambda: RBFKernel(1.0)(torch.zeros(3, 2), torch.zeros(3, 3)), "d="),
        (lambda: RBFKernel(1.0)(torch.zeros(3), torch.zeros(3, 3)), "x1"),
    ],
)
def test_bad_parameters_raise(make, param):
    with pytest.raises(ValueError, match=param):
        make()


@pytest.mark.gpu
def test_gram_on_cuda():
    k = RBFKernel([0.5, 1.0]).cuda()
    x = torch.randn(10, 2, device="cuda")
    torch.testing.assert_close(k(x, x).cpu(), k.cpu()(x.cpu(), x.cpu()))


@pytest.mark.parametrize("name", sorted(KERNELS))
@given(x=points)
def test_a_kernel_that_says_it_is_nonnegative_is(name, x):
    """Every kernel here says ``nonnegative`` (a float32 design of it is then floored by one
    threshold, ``design.safe32``), and its values at any points are >= 0."""
    k = KERNELS[name]()
    x = torch.tensor(x, dtype=torch.float64)
    assert k.nonnegative and bool((k(x, x.flip(0) * 2) >= 0).all())


def test_sums_products_and_scalings_are_nonnegative_only_of_nonnegative_kernels():
    """A kernel that does not say so (the base classes, a user's kernel) is taken as signed,
    and so is any sum, product or scaling with it."""
    from kernel_rl.rkhs.kernels import Kernel, StationaryKernel

    assert not Kernel.nonnegative and not StationaryKernel.nonnegative
    signed, rbf = RBFKernel(0.3), RBFKernel(0.3)
    signed.nonnegative = False
    assert not (rbf + signed).nonnegative and not (signed * rbf).nonnegative
    assert not (3.0 * signed).nonnegative and (3.0 * rbf).nonnegative
