"""Lengthscales in normalised observation units: their range, and the ones sized to a basis.

Observations reach a kernel normalised (the observation box onto [-1, 1]^d), so a lengthscale
is a fraction of the box's half-width: ``fill`` sizes kernels so that a basis of B points
spread over the box overlaps with its neighbours whatever d, and ``auto`` narrows that per
dimension to the spread of the data actually visited.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["AUTO", "FILL", "LENGTHSCALE_RANGE", "fill_lengthscale", "spread_lengthscales"]

#: normalised observation units: below this a kernel sees only its own centre (and x / l overflows)
LENGTHSCALE_RANGE = (1e-6, 1e6)
#: ``kernel.lengthscale: fill``: 1.25 times the spacing of ``algorithm.basis_size`` points filling
#: the normalised box [-1, 1]^d, i.e. 2.5 / basis_size^(1/d) (0.1 for d = 2 and 625 points).
FILL = "fill"
#: ``kernel.lengthscale: auto``: per dimension (ARD), the ``fill`` lengthscale times the first
#: batch's spread there (``spread_lengthscales``)
AUTO = "auto"


def fill_lengthscale(basis_size: int, d: int) -> float:
    """The ``fill`` lengthscale for a basis of ``basis_size`` kernels in d dimensions: wide
    enough that neighbouring kernels of a basis spread over the box overlap, whatever d."""
    return 2.5 / basis_size ** (1 / d)


def spread_lengthscales(z: Tensor, bounded: Tensor, fill: float) -> Tensor:
    """Per-dimension lengthscales [d] from inputs z [N, d] (normalised units): ``fill`` times
    the width of the visited data relative to the box's, 2 std_j / 2 (a box [-1, 1] has width 2,
    the data about 4 std_j), so kernels in a dimension the data barely spans are as narrow
    relative to it as ``fill`` is to a full box; never wider than ``fill`` in a dimension with a
    declared box (``bounded`` [d]); a constant dimension keeps ``fill``."""
    std = z.double().std(0)
    ratio = torch.where(bounded, (2 * std).clamp(max=1.0), 2 * std)
    return fill * torch.where(std > 1e-9, ratio, torch.ones_like(ratio))
