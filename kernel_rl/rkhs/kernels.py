"""Positive-definite kernels on R^d, in torch.

Every kernel is an ``nn.Module`` whose call ``k(x1 [N, d], x2 [M, d]) -> Gram [N, M]`` works on any
device and dtype (the kernel's buffers follow ``.to()``). Stationary kernels are functions of the
scaled distance r = ||(x - y) / lengthscale|| only, and decrease with r: ``k.profile(r)`` exposes
that radial profile, which the fast kernel-sum backends bound node by node. A kernel declares
what the kd-tree backend can do with it (``tree_terms``). Every kernel class registers itself
(``KERNELS``) and names its constructor's arguments (``arguments``), so ``kernel_from_config``
rebuilds any of them from a saved file: a new kernel is one class (here or in any module) and
one YAML file in ``configs/kernel/`` (``_target_`` names the class).

Kernels combine with ``+`` (sum), ``*`` (product) and ``c * k`` (positive scaling); all of these
stay positive definite.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from kernel_rl.registry import Registry

__all__ = [
    "Kernel",
    "StationaryKernel",
    "RBFKernel",
    "LaplacianKernel",
    "MaternKernel",
    "SumKernel",
    "ProductKernel",
    "ScaleKernel",
    "KERNELS",
    "has_random_features",
    "kernel_from_config",
]

KERNELS: Registry[Kernel] = Registry("kernel", package=__package__)


def neg_exp_(x: Tensor) -> Tensor:
    """exp(-x) in place, with x capped where exp(-x) would become a denormal float.

    Denormal arithmetic is tens of times slower on x86 (in exp and in the matmul that follows);
    the cap changes a kernel value by less than 1e-34 (float32) or 1e-300 (float64).
    """
    cap = 80.0 if x.dtype in (torch.float32, torch.float16, torch.bfloat16) else 700.0
    return x.clamp_(max=cap).neg_().exp_()


def _check_points(x: Tensor, name: str, dim: int | None) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 2:
        raise ValueError(f"{name} must have shape [N, d], got {tuple(x.shape)}")
    if dim is not None and x.shape[-1] != dim:
        raise ValueError(f"{name} has d={x.shape[-1]} but the kernel's lengthscale has d={dim}")


class Kernel(nn.Module):
    """A symmetric positive-definite function k(x, y) of two points of R^d."""

    #: input dimension the kernel is tied to (a per-dimension lengthscale), or None for any d.
    input_dim: int | None = None
    #: every value k(x, y) is >= 0 (a Gram's float32 factors are then floored by one threshold,
    #: ``kernel_rl.rkhs.design.safe32``); False unless the kernel says so.
    nonnegative: bool = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        KERNELS.add(cls)

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Gram matrix ``K[i, j] = k(x1[i], x2[j])``: x1 [N, d], x2 [M, d] -> [N, M]."""
        _check_points(x1, "x1", self.input_dim)
        _check_points(x2, "x2", self.input_dim)
        if x1.shape[-1] != x2.shape[-1]:
            raise ValueError(f"x1 has d={x1.shape[-1]} but x2 has d={x2.shape[-1]}")
        return self.gram(x1, x2)

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        """The Gram matrix without input validation (the hot path of kernel sums)."""
        raise NotImplementedError

    def diag(self, x: Tensor) -> Tensor:
        """``k(x[i], x[i])`` for x [N, d] -> [N]."""
        raise NotImplementedError

    def arguments(self) -> dict[str, Any]:
        """The constructor's arguments that rebuild this kernel: JSON-able values or kernels."""
        raise NotImplementedError

    def config(self) -> dict:
        """A plain dict (JSON-able) from which ``kernel_from_config`` rebuilds this kernel: its
        registered ``type`` and its ``arguments`` (kernels among them as their own configs)."""
        args = {k: v.config() if isinstance(v, Kernel) else v for k, v in self.arguments().items()}
        return {"type": KERNELS.name_of(type(self)), **args}

    def tree_terms(self) -> tuple[Tensor, str, float] | None:
        """(lengthscale, radial profile name, output scale) when the kd-tree backend can sum this
        kernel (``kernel_rl.rkhs.kernel_sum.tree.PROFILES`` names the compiled profiles), else None."""
        return None

    def __add__(self, other: Kernel) -> SumKernel:
        return SumKernel(self, other)

    def __mul__(self, other: Kernel | float) -> Kernel:
        if isinstance(other, Kernel):
            return ProductKernel(self, other)
        return ScaleKernel(self, other)

    __rmul__ = __mul__


def has_random_features(kernel: Kernel) -> bool:
    """Whether ``kernel`` is stationary with a spectral sampler, so random Fourier features of it
    exist (``StationaryKernel.spectral_sample``)."""
    return isinstance(kernel, StationaryKernel) and kernel.has_spectral_sampler


class StationaryKernel(Kernel):
    """k(x, y) = profile(||(x - y) / lengthscale||), with a profile that decreases from profile(0)=1.

    Args:
        lengthscale: a positive scalar, or one positive value per input dimension (shape [d]).
    """

    lengthscale: Tensor

    def __init__(self, lengthscale: float | Tensor | list[float]):
        super().__init__()
        ls = torch.as_tensor(lengthscale, dtype=torch.float64)
        if ls.ndim > 1 or ls.numel() == 0:
            raise ValueError(
                f"lengthscale must be a scalar or a 1-D tensor [d], got shape {tuple(ls.shape)}"
            )
        if not torch.isfinite(ls).all() or (ls <= 0).any():
            raise ValueError(f"lengthscale must be finite and > 0, got {ls.tolist()}")
        self.input_dim = int(ls.numel()) if ls.ndim == 1 else None
        # kept in float64: scale_inputs casts to the query dtype, so float64 sums stay exact
        self.register_buffer("lengthscale", ls)

    def scale_inputs(self, x: Tensor) -> Tensor:
        """x / lengthscale, in x's dtype: after it the kernel depends on Euclidean distance only."""
        return x / self.lengthscale.to(x.dtype)

    def profile(self, r: Tensor) -> Tensor:
        """k as a function of the scaled distance r >= 0 (any shape), non-increasing in r."""
        raise NotImplementedError

    #: the name of this profile in the kd-tree's compiled set, or None (no tree support)
    tree_profile: str | None = None

    #: whether ``spectral_sample`` exists, and the degrees of freedom of its multivariate t
    #: (None: a Gaussian)
    has_spectral_sampler: bool = False
    spectral_dof: float | None = None

    def spectral_sample(self, n: int, dim: int, generator: torch.Generator | None = None) -> Tensor:
        """n frequencies omega [n, dim] of the kernel's spectral measure (Bochner's theorem), in
        the scaled inputs' units: profile(||delta / lengthscale||) = E cos(omega . delta /
        lengthscale). Random Fourier features cos(omega . x / lengthscale + b), b ~ U[0, 2 pi),
        then have inner products whose mean is k (Rahimi & Recht, 2007). RBF: omega ~ N(0, I);
        Matern-nu: a multivariate t with 2 nu degrees of freedom (Laplacian: nu = 1/2), drawn on
        the CPU in float64."""
        if not self.has_spectral_sampler:
            raise NotImplementedError(f"{type(self).__name__} has no spectral sampler")
        if n < 1 or dim < 1:
            raise ValueError(f"n and dim must be >= 1, got {n}, {dim}")
        if self.input_dim is not None and dim != self.input_dim:
            raise ValueError(f"dim={dim} but the kernel's lengthscale has d={self.input_dim}")
        z = torch.randn(n, dim, generator=generator, dtype=torch.float64)
        if self.spectral_dof is None:
            return z
        # chi-square with nu' (an integer here: 1, 3, 5) degrees of freedom
        dof = int(self.spectral_dof)
        chi2 = torch.randn(n, dof, generator=generator, dtype=torch.float64).pow(2).sum(-1, True)
        return z * torch.sqrt(dof / chi2)

    def tree_terms(self) -> tuple[Tensor, str, float] | None:
        return None if self.tree_profile is None else (self.lengthscale, self.tree_profile, 1.0)

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        # exact differences: sqrt of the matmul expansion of r^2 loses precision near r = 0,
        # and these profiles are not smooth in r^2 (RBF, smooth in r^2, has its own fast path)
        z1, z2 = self.scale_inputs(x1), self.scale_inputs(x2)
        return self.profile(torch.cdist(z1, z2, compute_mode="donot_use_mm_for_euclid_dist"))

    def diag(self, x: Tensor) -> Tensor:
        return self.profile(x.new_zeros(x.shape[0]))

    def arguments(self) -> dict[str, Any]:
        return {"lengthscale": self.lengthscale.tolist()}

    def extra_repr(self) -> str:
        return f"lengthscale={self.lengthscale.tolist()}"


class RBFKernel(StationaryKernel):
    """Gaussian kernel k(x, y) = exp(-||x - y||^2 / (2 lengthscale^2))."""

    tree_profile = "rbf"
    has_spectral_sampler = True
    nonnegative = True

    def profile(self, r: Tensor) -> Tensor:
        return neg_exp_(0.5 * r * r)

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        # -r^2 / 2 = a.b - |a|^2/2 - |b|^2/2 as one matmul of augmented points [a, -|a|^2/2, 1] and
        # [b, 1, -|b|^2/2]; then one clamp and exp in place: two passes over the Gram block.
        # (-|z|^2 / 2 by a matrix-vector product, not a sum over the short last axis: see
        # docs/measurements.md, "Figures behind the code's choices")
        z1, z2 = self.scale_inputs(x1), self.scale_inputs(x2)
        half = z1.new_full((z1.shape[-1], 1), -0.5)
        u = torch.cat([z1, z1.pow(2) @ half, torch.ones_like(z1[:, :1])], -1)
        v = torch.cat([z2, torch.ones_like(z2[:, :1]), z2.pow(2) @ half], -1)
        cap = 80.0 if z1.dtype == torch.float32 else 700.0  # see neg_exp_
        return (u @ v.T).clamp_(min=-cap, max=0.0).exp_()


class LaplacianKernel(StationaryKernel):
    """Laplacian kernel k(x, y) = exp(-||x - y|| / lengthscale)."""

    tree_profile = "laplacian"
    has_spectral_sampler, spectral_dof = True, 1.0  # Matern-1/2
    nonnegative = True

    def profile(self, r: Tensor) -> Tensor:
        return neg_exp_(r.clone())


class MaternKernel(StationaryKernel):
    """Matérn kernel with smoothness nu in {1.5, 2.5}.

    nu = 1.5: (1 + sqrt(3) r) exp(-sqrt(3) r);  nu = 2.5: (1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r).
    """

    nonnegative = True

    def __init__(self, lengthscale: float | Tensor | list[float], nu: float = 2.5):
        if nu not in (1.5, 2.5):
            raise ValueError(f"nu must be 1.5 or 2.5, got {nu}")
        super().__init__(lengthscale)
        self.nu = float(nu)
        self.tree_profile = f"matern{int(nu * 10)}"
        self.has_spectral_sampler, self.spectral_dof = True, 2 * self.nu

    def profile(self, r: Tensor) -> Tensor:
        if self.nu == 1.5:
            s = math.sqrt(3.0) * r
            return (1.0 + s) * neg_exp_(s.clone())
        s = math.sqrt(5.0) * r
        return (1.0 + s + s * s / 3.0) * neg_exp_(s.clone())

    def arguments(self) -> dict[str, Any]:
        return {**super().arguments(), "nu": self.nu}

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, nu={self.nu}"


class _Combined(Kernel):
    def __init__(self, k1: Kernel, k2: Kernel):
        super().__init__()
        for name, k in (("k1", k1), ("k2", k2)):
            if not isinstance(k, Kernel):
                raise TypeError(f"{name} must be a Kernel, got {type(k).__name__}")
        if None not in (k1.input_dim, k2.input_dim) and k1.input_dim != k2.input_dim:
            raise ValueError(f"kernels disagree on d: {k1.input_dim} vs {k2.input_dim}")
        self.k1, self.k2 = k1, k2
        self.input_dim = k1.input_dim if k1.input_dim is not None else k2.input_dim
        self.nonnegative = k1.nonnegative and k2.nonnegative

    def arguments(self) -> dict[str, Any]:
        return {"k1": self.k1, "k2": self.k2}


class SumKernel(_Combined):
    """k(x, y) = k1(x, y) + k2(x, y)."""

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        return self.k1.gram(x1, x2).add_(self.k2.gram(x1, x2))

    def diag(self, x: Tensor) -> Tensor:
        return self.k1.diag(x) + self.k2.diag(x)


class ProductKernel(_Combined):
    """k(x, y) = k1(x, y) * k2(x, y)."""

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        return self.k1.gram(x1, x2).mul_(self.k2.gram(x1, x2))

    def diag(self, x: Tensor) -> Tensor:
        return self.k1.diag(x) * self.k2.diag(x)


class ScaleKernel(Kernel):
    """k(x, y) = outputscale * base(x, y), outputscale > 0."""

    def __init__(self, base: Kernel, outputscale: float):
        super().__init__()
        if not isinstance(base, Kernel):
            raise TypeError(f"base must be a Kernel, got {type(base).__name__}")
        c = float(outputscale)
        if not math.isfinite(c) or c <= 0:
            raise ValueError(f"outputscale must be finite and > 0, got {outputscale}")
        self.base, self.outputscale = base, c
        self.input_dim, self.nonnegative = base.input_dim, base.nonnegative

    def gram(self, x1: Tensor, x2: Tensor) -> Tensor:
        return self.base.gram(x1, x2).mul_(self.outputscale)

    def diag(self, x: Tensor) -> Tensor:
        return self.base.diag(x) * self.outputscale

    def arguments(self) -> dict[str, Any]:
        return {"base": self.base, "outputscale": self.outputscale}

    def tree_terms(self) -> tuple[Tensor, str, float] | None:
        terms = self.base.tree_terms()
        return None if terms is None else (terms[0], terms[1], terms[2] * self.outputscale)

    def extra_repr(self) -> str:
        return f"outputscale={self.outputscale}"


def kernel_from_config(config: dict) -> Kernel:
    """Rebuild a kernel from ``Kernel.config()``: the registered class of its ``type`` (a kernel
    defined outside the project is imported by its module path), called with the other entries
    (nested kernel configs rebuilt first). No code is unpickled."""
    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        raise ValueError(f"a kernel config is a dict with a 'type' name, got {config!r}")
    cls = KERNELS.get(config["type"])
    args = {
        k: kernel_from_config(v) if isinstance(v, dict) and "type" in v else v
        for k, v in config.items()
        if k != "type"
    }
    try:
        return cls(**args)
    except TypeError as err:  # arguments the class does not take
        raise ValueError(f"kernel config {config!r}: {err}") from None
