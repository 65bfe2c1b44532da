"""What a run's config leaves to data, fitted once from observations before anything read it.

``policy.normalize=auto`` leaves the normalisers' unbounded dimensions to data (their mean to 0,
their spread to +-1); ``kernel.lengthscale=auto`` leaves the ARD lengthscales of the kernels
built from the kernel group to the spread of the normalised observations. Both are fitted while
f is still zero (and a parametric part too), so the policy's mean had not depended on them (a
state-dependent exploration noise reads the features, unfitted until then); they are saved
with the policy and stay fixed after. A learner says from which observations (``Learner.fit``:
the first batch by default; an off-policy learner's replay at its first landmark draw).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import ObservationNormalizer, policy_of
from kernel_rl.rkhs.kernels import Kernel, StationaryKernel
from kernel_rl.rkhs.lengthscale import fill_lengthscale, spread_lengthscales

__all__ = ["fit_lengthscales", "fit_normalizers"]


def fit_normalizers(modules: Iterable[nn.Module], observations: Tensor) -> None:
    """Set the dimensions left to data of every ``ObservationNormalizer`` inside ``modules``
    (the actor's, a critic's: the same statistics) from observations [..., d]; once (a fitted
    normaliser ignores later calls)."""
    for module in modules:
        for norm in module.modules():
            if isinstance(norm, ObservationNormalizer):
                norm.fit_(observations)


def fit_lengthscales(
    actor: ProbabilisticActor, kernels: Sequence[Kernel], basis_size: int, observations: Tensor
) -> None:
    """The ARD lengthscales of the policy's kernel and of ``kernels`` (a learner's that follow
    it) from the spread of observations [..., d] in the policy's features (after the
    normalisers), the dimensions without spread at the fill of ``basis_size`` points."""
    policy = policy_of(actor)
    flat = observations.reshape(-1, observations.shape[-1]).to(policy.function.centres.dtype)
    z = policy.features(flat)
    norm = next(m for m in actor.modules() if isinstance(m, ObservationNormalizer))
    lengthscale = spread_lengthscales(z, norm.bounded, fill_lengthscale(basis_size, z.shape[-1]))
    for kernel in [policy.function.kernel, *kernels]:
        assert isinstance(kernel, StationaryKernel)  # validated
        kernel.lengthscale.copy_(lengthscale.to(kernel.lengthscale))
