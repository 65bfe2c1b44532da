"""kernel_rl: non-parametric policy search in a Reproducing Kernel Hilbert Space."""

from kernel_rl.kernels import (
    Kernel,
    LaplacianKernel,
    MaternKernel,
    ProductKernel,
    RBFKernel,
    ScaleKernel,
    StationaryKernel,
    SumKernel,
    kernel_from_config,
)
from kernel_rl.policy import (
    ActionSpace,
    KernelPolicy,
    ObservationNormalizer,
    make_kernel_actor,
    policy_of,
    predict,
)
from kernel_rl.rkhs import RKHSFunction
from kernel_rl.serialization import load_policy, save_policy

__all__ = [
    "ActionSpace",
    "Kernel",
    "KernelPolicy",
    "LaplacianKernel",
    "MaternKernel",
    "ObservationNormalizer",
    "ProductKernel",
    "RBFKernel",
    "RKHSFunction",
    "ScaleKernel",
    "StationaryKernel",
    "SumKernel",
    "kernel_from_config",
    "load_policy",
    "make_kernel_actor",
    "policy_of",
    "predict",
    "save_policy",
]
