"""Target networks of kernel policies: a soft update of RKHS functions.

TorchRL's ``SoftUpdate`` lerps only the target entries whose source requires grad. An RKHS
function's terms are buffers (``centres``, ``coefficients``, ``count``), so under a stock
``SoftUpdate`` a kernel actor's target copy (``TD3Loss``'s, or any loss built with
``delay_actor=True``) keeps the function it started with, silently. ``KernelSoftUpdate`` is the
working call: the parameters as ``SoftUpdate`` moves them, and each target function

    f_target <- (1 - tau) f_target + tau f

in H: on shared centres (the usual case: a learner whose basis stays put between refreshes) the
coefficients are interpolated, exactly; otherwise the interpolation is projected by least squares
in H onto f's centres (``kernel_rl.rkhs.compression.project``), so the target holds f's centres
from then on. The networks' other buffers (a kernel policy's observation normaliser, fitted on the
first batch after the target was copied; a kernel lengthscale set from that batch) are copied
from the source at every step, and by ``copy_buffers_`` when asked: a target acts on the
observations as its source does.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule, SoftUpdate

from kernel_rl.rkhs.compression import project
from kernel_rl.rkhs.function import RKHSFunction

__all__ = [
    "KernelSoftUpdate",
    "copy_buffers_",
    "soft_update_",
    "kernel_functions",
    "soft_update_function_",
]

#: the buffers of an RKHS function, as ``TensorDict.from_module`` names them
TERMS = ("centres", "coefficients", "count")


def kernel_functions(module: torch.nn.Module) -> dict[tuple[str, ...], RKHSFunction]:
    """The RKHS functions inside ``module``, by their key path in ``TensorDict.from_module``."""
    return {
        tuple(name.split(".")): m
        for name, m in module.named_modules()
        if isinstance(m, RKHSFunction) and name
    }


@torch.no_grad()
def soft_update_function_(
    target: TensorDictBase, source: TensorDictBase, function: RKHSFunction, tau: float
) -> None:
    """target <- (1 - tau) target + tau source, for one function's terms (TensorDicts with
    ``centres`` [C, d], ``coefficients`` [C, A], ``count`` []) written in place; ``function``
    gives the kernel."""
    n_s, n_t = int(source["count"]), int(target["count"])
    c_s, a_s = source["centres"][:n_s], source["coefficients"][:n_s]
    c_t, a_t = target["centres"][:n_t], target["coefficients"][:n_t]
    if n_s == n_t and torch.equal(c_s, c_t):
        target["coefficients"][:n_t].lerp_(a_s, tau)
        return
    mixed = project(
        function.kernel,
        torch.cat([c_t, c_s]).double(),
        torch.cat([(1 - tau) * a_t.double(), tau * a_s.double()]),
        c_s.double(),
    )
    target["centres"].zero_()
    target["coefficients"].zero_()
    target["centres"][:n_s] = c_s
    target["coefficients"][:n_s] = mixed.coefficients.to(target["coefficients"].dtype)
    target["count"].fill_(n_s)


class KernelSoftUpdate(SoftUpdate):
    """``SoftUpdate`` whose ``step`` also moves the kernel functions of the loss's target
    networks (see the module docstring); ``tau`` or ``eps = 1 - tau`` as for ``SoftUpdate``.

    Example::

        loss = TD3Loss(kernel_actor, qvalue, action_spec=spec)
        updater = KernelSoftUpdate(loss, tau=0.005)
        ...
        updater.step()  # after each optimisation step
    """

    def __init__(
        self, loss_module: LossModule, *, eps: float | None = None, tau: float | None = None
    ):
        self._functions: list[tuple[str, tuple[str, ...], RKHSFunction]] = []
        #: per source (``<network>_params``), the keys of its other buffers
        self._buffers: dict[str, list[tuple[str, ...]]] = {}
        for name, _ in loss_module.named_children():
            if name.startswith("target_") and name.endswith("_params"):
                network = getattr(loss_module, name[len("target_") : -len("_params")], None)
                if isinstance(network, torch.nn.Module) and (paths := kernel_functions(network)):
                    source_name = name[len("target_") :]
                    for path, function in paths.items():
                        self._functions.append((source_name, path, function))
                    leaves = getattr(loss_module, source_name).items(True, True)
                    keys = [(k if isinstance(k, tuple) else (k,), v) for k, v in leaves]
                    terms = {(*p, t) for p in paths for t in TERMS}  # interpolated, not copied
                    self._buffers[source_name] = [
                        k for k, v in keys if not v.requires_grad and k not in terms
                    ]
        super().__init__(loss_module, eps=eps, tau=tau)

    def step(self) -> None:
        super().step()
        self.copy_buffers_()
        for source_name, path, function in self._functions:
            source = getattr(self.loss_module, source_name).get(path)
            target = getattr(self.loss_module, f"target_{source_name}").get(path)
            soft_update_function_(target, source, function, 1 - self.eps)

    @torch.no_grad()
    def copy_buffers_(self) -> None:
        """Copy the kernel networks' buffers other than their functions' terms (a fitted
        observation normaliser, the kernels' lengthscales) from each source into its target."""
        for source_name, keys in self._buffers.items():
            source = getattr(self.loss_module, source_name)
            target = getattr(self.loss_module, f"target_{source_name}")
            for key in keys:
                target.get(key).copy_(source.get(key))


@torch.no_grad()
def soft_update_(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source for two modules of one structure (a target copy
    of a kernel actor): each parameter interpolated, each RKHS function by
    ``soft_update_function_`` (in H), every other buffer (a fitted normaliser, lengthscales)
    copied."""
    functions = kernel_functions(source)
    modules = dict(target.named_modules())
    for path, function in functions.items():
        into = TensorDict.from_module(modules[".".join(path)])
        soft_update_function_(into, TensorDict.from_module(function), function, tau)
    for mine, theirs in zip(target.parameters(), source.parameters(), strict=True):
        mine.lerp_(theirs, tau)
    copy_buffers_(target, source)


@torch.no_grad()
def copy_buffers_(target: torch.nn.Module, source: torch.nn.Module) -> None:
    """Copy every buffer of ``source`` into ``target`` (one structure) but its RKHS functions'
    terms: a target acts on the observations as its source does."""
    terms = {".".join((*path, term)) for path in kernel_functions(source) for term in TERMS}
    for (name, mine), theirs in zip(target.named_buffers(), source.buffers(), strict=True):
        if name not in terms:
            mine.copy_(theirs)
