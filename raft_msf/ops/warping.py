"""3-D projection, warping and splatting ops (temporary: reference path only; the C++ kernels are being added)."""

from __future__ import annotations

from typing import Optional, Tuple

from torch import Tensor

from . import reference

__all__ = ["project_scene_flow", "bilinear_sample", "warp_by_scene_flow", "forward_splat"]


def project_scene_flow(disp: Tensor, sf: Tensor, K: Tensor, baseline: float = 0.54,
                       min_depth: float = 1e-3, max_depth: float = 80.0) -> Tuple[Tensor, Tensor]:
    return reference.project_scene_flow(disp, sf, K, baseline, min_depth, max_depth)


def bilinear_sample(image: Tensor, coords: Tensor) -> Tuple[Tensor, Tensor]:
    return reference.bilinear_sample(image, coords)


def warp_by_scene_flow(image: Tensor, disp: Tensor, sf: Tensor, K: Tensor, baseline: float = 0.54,
                       min_depth: float = 1e-3, max_depth: float = 80.0) -> Tuple[Tensor, Tensor]:
    return reference.warp_by_scene_flow(image, disp, sf, K, baseline, min_depth, max_depth)


def forward_splat(flow: Tensor, values: Optional[Tensor] = None) -> Tensor:
    return reference.forward_splat(flow, values)
