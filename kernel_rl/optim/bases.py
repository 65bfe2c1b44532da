"""The basis a functional direction is solved on: B centres, picked from the visited points.

Each basis is a class registered under its ``name`` (``BASES``; ``algorithm.basis`` names one):

- ``samples``: g's own (distinct) centres, so the vanilla direction is g itself, exactly; its
  norm costs O(N^2): the paper's unprojected update, for small batches only;
- ``batch``: a uniform random subset of ``size`` of the gradient's distinct centres (any d);
- ``grid``: a regular grid of ``round(size ** (1/d))`` points per dimension over the normalised
  observation box [-1, 1]^d (d <= 3): the same centres every iteration, so f never holds more
  than B kernels and needs no compression;
- ``landmarks``: ``size`` of the distinct centres chosen by k-means++ seeding (each next one
  drawn with probability proportional to its squared distance from the nearest one chosen), so
  that rare regions of the visited states get basis kernels too (any d; Arthur & Vassilvitskii,
  2007, as Nystrom landmarks);
- ``auto``: the grid for d <= 3, else ``batch``.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor

from kernel_rl.registry import Registry

__all__ = [
    "Basis",
    "SampleBasis",
    "RandomBasis",
    "LandmarkBasis",
    "GridBasis",
    "AutoBasis",
    "BASES",
    "make_basis",
]

BASES: Registry[Basis] = Registry("basis", package=__package__)

#: the largest observation dimension a grid fills
GRID_MAX_DIM = 3


class Basis:
    """``basis(points [N, d]) -> centres [B, d]``.

    Args:
        size: B (a grid's points per dimension are ``round(size ** (1/d))``, at least 2).
        generator: the random draws' generator (the optimizer's own, if None).
    """

    name: ClassVar[str]
    #: the basis is g's own centres: a direction that is the identity there needs no solve
    own_centres: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        BASES.add(cls)

    def __init__(self, size: int = 500, generator: torch.Generator | None = None):
        if isinstance(size, bool) or int(size) != size or size < 1:
            raise ValueError(f"basis size must be a positive integer, got {size}")
        self.size, self.generator = int(size), generator

    def is_grid(self, d: int) -> bool:
        """Whether the basis in dimension d is a grid (which does not depend on the points)."""
        return False

    def count(self, d: int) -> int:
        """The most centres this basis has in dimension d."""
        return self.size

    def __call__(self, centres: Tensor) -> Tensor:
        """[B, d] basis centres for a gradient with distinct centres [N, d]."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self.size})"


class SampleBasis(Basis):
    name = "samples"
    own_centres = True

    def __call__(self, centres: Tensor) -> Tensor:
        return centres


def random_subset(centres: Tensor, size: int, generator: torch.Generator | None) -> Tensor:
    """``size`` of the rows of ``centres`` [N, d], drawn uniformly without replacement."""
    perm = torch.randperm(centres.shape[0], generator=generator)[:size]
    return centres[perm.to(centres.device)]


class RandomBasis(Basis):
    name = "batch"

    def __call__(self, centres: Tensor) -> Tensor:
        return random_subset(centres, self.size, self.generator)


def kmeans_plus_plus(points: Tensor, size: int, generator: torch.Generator | None) -> Tensor:
    """``size`` rows of ``points`` [N, d] by k-means++ seeding: the first uniformly, each next
    with probability proportional to its squared distance from the nearest row chosen (all of
    them when N <= size; fewer when the rest coincide with chosen rows)."""
    n = points.shape[0]
    if n <= size:
        return points
    first = int(torch.randint(n, (1,), generator=generator))
    chosen = [first]
    d2 = (points - points[first]).square_().sum(1)
    for _ in range(size - 1):
        total = d2.sum()
        if not total > 0:
            break
        # the draw on the CPU, where the generator lives
        i = int(torch.multinomial((d2 / total).cpu(), 1, generator=generator))
        chosen.append(i)
        torch.minimum(d2, (points - points[i]).square_().sum(1), out=d2)
    return points[torch.tensor(chosen, device=points.device)]


class LandmarkBasis(Basis):
    name = "landmarks"

    def __call__(self, centres: Tensor) -> Tensor:
        return kmeans_plus_plus(centres, self.size, self.generator)


class GridBasis(Basis):
    name = "grid"

    def is_grid(self, d: int) -> bool:
        return True

    def points_per_dim(self, d: int) -> int:
        return max(2, round(self.size ** (1 / d)))

    def count(self, d: int) -> int:
        return self.points_per_dim(d) ** d if self.is_grid(d) else self.size

    def __call__(self, centres: Tensor) -> Tensor:
        d = centres.shape[1]
        if d > GRID_MAX_DIM:
            raise ValueError(f"basis=grid needs d <= {GRID_MAX_DIM}, got d={d}: use basis=batch")
        axis = torch.linspace(
            -1, 1, self.points_per_dim(d), dtype=centres.dtype, device=centres.device
        )
        return torch.cartesian_prod(*[axis] * d).reshape(-1, d)


class AutoBasis(GridBasis):
    name = "auto"

    def is_grid(self, d: int) -> bool:
        return d <= GRID_MAX_DIM

    def __call__(self, centres: Tensor) -> Tensor:
        if self.is_grid(centres.shape[1]):
            return super().__call__(centres)
        return random_subset(centres, self.size, self.generator)


def make_basis(name: str, size: int = 500, generator: torch.Generator | None = None) -> Basis:
    """The basis registered as ``name`` (``BASES``), of ``size`` centres."""
    return BASES.get(name)(size, generator)
