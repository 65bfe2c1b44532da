"""Critics for a value-function baseline (paper §5): an MLP and a kernel ridge regression.

Both are TensorDict modules reading ``"observation"`` and writing ``"state_value"`` [..., 1],
and both regress on value targets with one method, ``fit(observation, target, generator)``: the
MLP takes Adam steps until its loss stops falling, the kernel critic is refitted exactly.
``fitter(observation, generator)`` returns that fit for fixed observations as a function of the
targets, which the kernel critic makes cheap after its first call.
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, cast

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import MLP, ValueOperator

from kernel_rl.policy import ObservationNormalizer
from kernel_rl.registry import Registry
from kernel_rl.rkhs.design import Design
from kernel_rl.rkhs.function import RKHSFunction
from kernel_rl.rkhs.kernels import Kernel
from kernel_rl.rkhs.ridge import SketchedRidge, ridge_system

__all__ = ["CRITICS", "Critic", "KernelRidgeCritic", "MLPCritic"]


#: the ``critic`` group's options by name (``none``: no critic)
CRITICS: Registry[Critic] = Registry("critic", package=__package__, optional=True)


class Critic(TensorDictModule):
    """A value module: ``observation`` [..., d] -> ``state_value`` [..., 1], regressed on value
    targets by ``fit`` (and ``fitter``, the fit for fixed observations as a function of the
    targets). Each subclass is an option of the ``critic`` group, registered in ``CRITICS`` under
    its ``name`` and built from its config node by ``from_config``."""

    name: ClassVar[str]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        CRITICS.add(cls)

    @classmethod
    def from_config(
        cls,
        node: Mapping[str, Any],
        observation_dim: int,
        normalizer: ObservationNormalizer | None,
        kernel: Callable[[Any], Kernel],
        budget: int,
    ) -> Critic:
        """The option built from its ``critic`` node; ``kernel(lengthscale)`` makes the kernel
        group's kernel, ``budget`` is the size of a kernel critic's basis."""
        raise NotImplementedError

    def fit(
        self, observation: Tensor, target: Tensor, generator: torch.Generator | None = None
    ) -> float:
        """Regress on observation [N, d] and target [N] or [N, 1]; the mean squared error."""
        raise NotImplementedError

    def fitter(
        self,
        observation: Tensor,
        generator: torch.Generator | None = None,
        design: Design | None = None,
        hold: bool | None = None,
    ) -> Callable[[Tensor], float]:
        """``target -> fit(observation, target)``, with what does not depend on the target
        computed once."""
        raise NotImplementedError


class MLPCritic(ValueOperator, Critic):
    """A torchrl ``ValueOperator``: observation [..., d] -> state_value [..., 1] (tanh MLP),
    with its own Adam optimizer (``optimizer``, checkpointed by the training loop).

    Args:
        observation_dim: d.
        hidden: hidden layer widths.
        normalizer: observation map applied first (none if None).
        lr: Adam's learning rate.
        updates: most Adam steps per ``fit``.
        patience: ``fit`` stops after this many steps without a 0.1% improvement.
    """

    name = "mlp"

    def __init__(
        self,
        observation_dim: int,
        hidden: tuple[int, ...] = (64, 64),
        normalizer: ObservationNormalizer | None = None,
        lr: float = 1e-3,
        updates: int = 5,
        patience: int = 5,
        in_key: str = "observation",
    ):
        mlp = MLP(
            in_features=observation_dim,
            out_features=1,
            num_cells=list(hidden),
            activation_class=nn.Tanh,
        )
        body = mlp if normalizer is None else nn.Sequential(normalizer, mlp)
        super().__init__(body, in_keys=[in_key], out_keys=["state_value"])
        self.updates, self.patience = int(updates), int(patience)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=lr)

    @classmethod
    def from_config(
        cls,
        node: Mapping[str, Any],
        observation_dim: int,
        normalizer: ObservationNormalizer | None,
        kernel: Callable[[Any], Kernel],
        budget: int,
    ) -> Critic:
        return cls(observation_dim, tuple(node["hidden"]), normalizer, node["lr"], node["updates"])

    def fitter(
        self,
        observation: Tensor,
        generator: torch.Generator | None = None,
        design: Design | None = None,
        hold: bool | None = None,
    ) -> Callable[[Tensor], float]:
        """``target -> fit(observation, target)``: the MLP has nothing to precompute (and no
        basis: ``design`` and ``hold`` are not read)."""
        return lambda target: self.fit(observation, target, generator)

    def fit(
        self, observation: Tensor, target: Tensor, generator: torch.Generator | None = None
    ) -> float:
        """Full-batch Adam steps on the mean squared error to target [N] or [N, 1] (at most
        ``updates``, fewer when the loss stops falling); returns the best loss seen."""
        td = TensorDict({self.in_keys[0]: observation}, batch_size=[observation.shape[0]])
        best, stale = float("inf"), 0
        for _ in range(self.updates):
            self.optimizer.zero_grad()
            value = self(td.clone())[self.out_keys[0]]
            err = ((value - target.reshape(value.shape).to(value.dtype)) ** 2).mean()
            err.backward()
            self.optimizer.step()
            current = float(err.detach())
            stale = stale + 1 if current > best * (1 - 1e-3) else 0
            best = min(best, current)
            if stale >= self.patience:
                break
        return best


class _KernelValue(nn.Module):
    """V = function(normalizer(observation)); at the samples of the last fit's held design
    (whose basis is the function's centres) V is that design's ``apply`` of the coefficients,
    one matrix product where a kernel sum evaluates the N x B kernels again. The design is
    weakly referenced: it lives as long as the update that made it."""

    def __init__(self, function: RKHSFunction, normalizer: ObservationNormalizer):
        super().__init__()
        self.function, self.normalizer = function, normalizer
        self.design: weakref.ref[Design] | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "design": None}  # a weak reference does not pickle

    def forward(self, observation: Tensor) -> Tensor:
        z = self.normalizer(observation)
        phi, f = None if self.design is None else self.design(), self.function
        if phi is not None and self._fits(phi, z):
            value = phi.apply(f.active_coefficients).reshape(*z.shape[:-1], 1)
            return value.to(observation.dtype)
        return f(z).to(observation.dtype)

    def _fits(self, phi: Design, z: Tensor) -> bool:
        centres = self.function.active_centres
        return (
            centres.shape == phi.basis.shape
            and torch.equal(centres.double(), phi.basis)
            and phi.matches(self.function.kernel, z.reshape(-1, z.shape[-1]))
        )


class KernelRidgeCritic(Critic):
    """V(y) = sum_j alpha_j k(b_j, y) fitted by kernel ridge regression of returns on observations.

    ``fit`` uses the subset-of-regressors form on a random basis of at most ``budget`` samples:
    alpha = (K_nb^T K_nb / N + ridge * K_bb)^{-1} K_nb^T target / N, which is exact kernel ridge
    regression (with ridge N * ridge) when every sample is in the basis.

    Args:
        kernel: kernel on normalised observations.
        observation_dim: d.
        ridge: the regulariser lambda > 0.
        budget: basis size.
        normalizer: observation map (identity if None).
        max_samples: fit on at most this many samples, drawn uniformly (None: all of them).
        solver: ``sketch`` (conjugate gradients preconditioned by the Gram of ``sketch_rows``
            sampled rows, ``kernel_rl.rkhs.ridge``: O(m B^2 + iterations N B)) or ``direct``
            (the full Gram, factored: O(N B^2)).
        sketch_rows: m, the sketch's rows.
        tol: the sketch's accuracy: its fitted values within ``tol`` RMS(target) of the exact
            fit's (RMS over the samples; an a posteriori estimate).
    """

    name = "kernel"
    SOLVERS = ("sketch", "direct")
    #: most CG iterations before the direct solve takes over (saying so)
    MAX_ITERATIONS = 100

    @classmethod
    def from_config(
        cls,
        node: Mapping[str, Any],
        observation_dim: int,
        normalizer: ObservationNormalizer | None,
        kernel: Callable[[Any], Kernel],
        budget: int,
    ) -> Critic:
        return cls(kernel(node["lengthscale"]), observation_dim, node["ridge"], budget, normalizer,
                   max_samples=node["max_samples"], solver=node["solver"],
                   sketch_rows=node["sketch_rows"], tol=node["tol"])  # fmt: skip

    def __init__(
        self,
        kernel: Kernel,
        observation_dim: int,
        ridge: float = 1e-2,
        budget: int = 500,
        normalizer: ObservationNormalizer | None = None,
        in_key: str = "observation",
        max_samples: int | None = None,
        solver: str = "sketch",
        sketch_rows: int = 20_000,
        tol: float = 1e-2,
    ):
        if not ridge > 0:
            raise ValueError(f"ridge must be > 0, got {ridge}")
        if solver not in self.SOLVERS:
            raise ValueError(f"solver must be one of {self.SOLVERS}, got {solver!r}")
        if not (sketch_rows >= 1 and tol > 0):
            raise ValueError(f"sketch_rows must be >= 1 and tol > 0, got {sketch_rows}, {tol}")
        function = RKHSFunction(kernel, observation_dim, 1, capacity=budget, dtype=torch.float64)
        normalizer = normalizer or ObservationNormalizer.identity(observation_dim)
        super().__init__(
            _KernelValue(function, normalizer), in_keys=[in_key], out_keys=["state_value"]
        )
        self.ridge, self.budget, self.max_samples = float(ridge), int(budget), max_samples
        self.solver, self.sketch_rows, self.tol = solver, int(sketch_rows), float(tol)
        #: the last fit's solve: the solver and its CG iterations (0 for a direct solve)
        self.last_solve: dict[str, Any] = {}

    @property
    def function(self) -> RKHSFunction:
        return cast(_KernelValue, self.module).function

    def fit(
        self, observation: Tensor, target: Tensor, generator: torch.Generator | None = None
    ) -> float:
        """Refit on observation [N, d] and target [N] or [N, 1]; returns the mean squared error
        of the fit on these samples (see ``fitter``)."""
        return self.fitter(observation, generator, hold=False)(target)

    @torch.no_grad()
    def fitter(
        self,
        observation: Tensor,
        generator: torch.Generator | None = None,
        design: Design | None = None,
        hold: bool | None = None,
    ) -> Callable[[Tensor], float]:
        """A refit on fixed observations [N, d]: each call fits the critic to target [N] or
        [N, 1] and returns the fit's mean squared error on the samples. ``hold``: whether its
        own design keeps Phi in memory (``Design``; False for a fit used once, which a held
        Phi only slows; the sketch solver holds it wherever it fits, in float32, since its
        iterations read it again).

        The basis is ``design``'s where given (the iteration's design, whose products are reused
        where it is the design of these observations in this critic's kernel), else at most
        ``budget`` observations drawn at random. Every product is float64 (exact products of
        the held entries): the systems square the condition (a float32 Gram moved a
        near-interpolating fit by 8e-3, and float32 refinement diverges on the default run's
        systems, ``kernel_rl.rkhs.ridge``); rounding Phi's entries to float32 moves the fit's
        objective by 1e-5 of the targets' mean square there, below ``tol``'s estimate.

        ``solver=sketch`` on a held design: conjugate gradients preconditioned by the Gram of
        ``sketch_rows`` sampled rows (factored at the first call), each later call starting
        from the last solution (the sweeps change the targets, not the rows); where CG has not
        met ``tol`` in ``MAX_ITERATIONS`` iterations the direct solve takes over with a
        warning. ``direct`` (and a design not held): the normal equations are accumulated and
        factored at the first call (O(N B^2) time, O(B^2) memory: ``Design.moments``); later
        calls cost O(N B) (Phi^T target only). With ``critic.basis=shared`` or ``policy`` the
        learner refits one fitter on every sweep's new targets; with ``fresh`` it draws a new
        one per sweep.
        """
        z = cast(_KernelValue, self.module).normalizer(
            observation.reshape(-1, observation.shape[-1]).double()
        )
        keep = None
        if self.max_samples is not None and z.shape[0] > self.max_samples:
            keep = torch.randperm(z.shape[0], generator=generator)[: self.max_samples]
            keep = keep.to(z.device)
            z = z[keep]
        k, sketch = self.function.kernel, self.solver == "sketch"
        if design is not None and design.matches(k, z):
            phi = design
        else:
            basis = (
                design.basis if design is not None
                else z[torch.randperm(z.shape[0], generator=generator).to(z.device)[: self.budget]]
            )  # fmt: skip
            phi = (
                Design(k, z, basis, hold=None) if sketch  # held where it fits, in float32
                else Design(k, z, basis, hold=hold, products=torch.float64)
            )  # fmt: skip
        sketch = sketch and phi.held
        n = z.shape[0]
        state: dict[str, Any] = {}  # the factored system and the last solution

        def direct(y: Tensor) -> tuple[Tensor, float]:
            if "lu" not in state:  # the first fit: Phi^T y and Phi^T Phi in one pass
                cross, gram = phi.moments(y, products=torch.float64)  # it squares the condition
                state["gram"] = gram[:, 0, :, 0]
                a = ridge_system(state["gram"], n, self.ridge, k.gram(phi.basis, phi.basis))
                state["lu"], state["pivots"] = torch.linalg.lu_factor(a)
            else:
                cross = phi.cross(y)
            assert cross is not None
            alpha = torch.linalg.lu_solve(state["lu"], state["pivots"], cross / n)
            # ||Phi alpha - y||^2 = y^T y - 2 alpha^T Phi^T y + alpha^T Phi^T Phi alpha
            sse = (
                (y * y).sum() - 2 * (alpha * cross).sum() + (alpha * (state["gram"] @ alpha)).sum()
            )
            self.last_solve = {"solver": "direct", "iterations": 0}
            return alpha, float(sse.clamp_min(0) / n)

        def sketched(y: Tensor) -> tuple[Tensor, float]:
            if "cg" not in state:
                k_bb = k.gram(phi.basis, phi.basis)
                state["cg"] = SketchedRidge(phi, k_bb, self.ridge, self.sketch_rows, generator)
            solution = state["cg"].solve(y, self.tol, self.MAX_ITERATIONS, state.get("alpha"))
            if not solution.converged:
                warnings.warn(
                    f"the kernel critic's CG did not reach tol={self.tol} in "
                    f"{self.MAX_ITERATIONS} iterations (estimate {solution.estimate:.2e}): solving "
                    "its normal equations directly",
                    RuntimeWarning,
                    stacklevel=3,
                )
                return direct(y)
            state["alpha"] = solution.alpha
            self.last_solve = {"solver": "sketch", "iterations": solution.iterations}
            return solution.alpha, float((solution.fitted - y).square().mean())

        @torch.no_grad()
        def refit(target: Tensor) -> float:
            y = target.reshape(-1, 1).double().to(z.device)
            y = y if keep is None else y[keep]
            alpha, mse = sketched(y) if sketch else direct(y)
            self.function.assign_(phi.basis, alpha)
            cast(_KernelValue, self.module).design = weakref.ref(phi) if phi.held else None
            return mse

        return refit
