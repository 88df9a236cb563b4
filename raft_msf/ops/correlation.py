"""Correlation ops (temporary: reference path only; the C++ kernels are being added)."""

from __future__ import annotations

import math
from typing import List, Optional

from torch import Tensor

from . import reference

__all__ = ["corr_pyramid", "corr_lookup", "corr_lookup_alt", "CorrBlock", "AlternateCorrBlock"]


def corr_pyramid(fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, scale: Optional[float] = None) -> List[Tensor]:
    return reference.corr_pyramid(fmap1, fmap2, num_levels, scale)


def corr_lookup(pyramid: List[Tensor], coords: Tensor, radius: int = 4) -> Tensor:
    return reference.corr_lookup(pyramid, coords, radius)


def corr_lookup_alt(
    fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None
) -> Tensor:
    return reference.corr_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale)


class CorrBlock:
    def __init__(self, fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None):
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1) ** 2
        self.pyramid = corr_pyramid(fmap1, fmap2, num_levels, scale)

    def __call__(self, coords: Tensor) -> Tensor:
        return corr_lookup(self.pyramid, coords, self.radius)


class AlternateCorrBlock:
    def __init__(self, fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None):
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1) ** 2
        self.scale = 1.0 / math.sqrt(fmap1.shape[1]) if scale is None else scale
        self.fmap1, self.fmap2 = fmap1, fmap2

    def __call__(self, coords: Tensor) -> Tensor:
        return corr_lookup_alt(self.fmap1, self.fmap2, coords, self.num_levels, self.radius, self.scale)
