"""kernel_rl: non-parametric policy search in a Reproducing Kernel Hilbert Space."""

from kernel_rl.policy import (
    ActionSpace,
    KernelPolicy,
    ObservationNormalizer,
    make_kernel_actor,
    policy_of,
    predict,
)
from kernel_rl.policy_file import load_policy, save_policy
from kernel_rl.rkhs.function import RKHSFunction
from kernel_rl.rkhs.kernels import (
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
