"""Camera conventions, disparity <-> depth, projection helpers.

Conventions (used everywhere in the package):

* Pixel coordinates: pixel centres at integers, x (column) first, u in 0..W-1, v in 0..H-1
  (align_corners=True semantics for every resize and sample).
* Intrinsics K are (B, 3, 3) for the image size they are used with; resizing scales f and c by
  plain multiplication (no half-pixel shift), cropping subtracts the crop offset.
* Disparity ``disp`` is normalised by the image width: disparity in pixels = disp * W.
  Depth Z = f_x * b / (disp * W), clamped to [MIN_DEPTH_M, MAX_DEPTH_M]. Both disp and depth
  are resolution invariant (f_x scales with W).
* Scene flow ``sf`` is metric (metres), in the camera frame of the source image.
"""

from __future__ import annotations

from typing import Literal, Tuple

import torch
from torch import Tensor

__all__ = [
    "KITTI_BASELINE_M",
    "MIN_DEPTH_M",
    "MAX_DEPTH_M",
    "MAX_DISP_FRACTION",
    "DISP_EPS",
    "check_intrinsics",
    "scale_intrinsics",
    "pool_intrinsics",
    "crop_intrinsics",
    "FLIP_CONVENTIONS",
    "FlipConvention",
    "check_flip_convention",
    "flip_intrinsics",
    "pixel_grid",
    "disp_to_depth",
    "depth_to_disp",
    "backproject",
    "project",
    "scene_flow_to_optical_flow",
    "disp_after_scene_flow",
]

#: KITTI stereo baseline in metres. The rectified calibration gives ~0.533 m
#: ((P_rect_02[0,3] - P_rect_03[0,3]) / f); Self-Mono-SF and RAFT-MSF use 0.54 everywhere.
KITTI_BASELINE_M = 0.54
#: Depth range in metres: the KITTI evaluation cap (80 m) and the near clamp of Self-Mono-SF.
MIN_DEPTH_M = 1e-3
MAX_DEPTH_M = 80.0
#: Disparity is sigmoid(logit) * MAX_DISP_FRACTION of the image width (MonoDepth convention).
MAX_DISP_FRACTION = 0.3
#: Guards the division by disparity (as in Self-Mono-SF's depth formula).
DISP_EPS = 1e-8


def check_intrinsics(K: Tensor, name: str = "K") -> None:
    """Raise ValueError unless K is a (B, 3, 3) tensor with positive focal lengths."""
    if K.dim() != 3 or K.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must be a (B, 3, 3) intrinsics tensor, got shape {tuple(K.shape)}")
    if not bool(torch.all(K[:, 0, 0] > 0)) or not bool(torch.all(K[:, 1, 1] > 0)):
        raise ValueError(f"{name} must have positive focal lengths f_x, f_y, got {K[:, 0, 0].tolist()}, {K[:, 1, 1].tolist()}")


def scale_intrinsics(K: Tensor, scale_x: float, scale_y: float) -> Tensor:
    """Intrinsics after resizing the image by (scale_x, scale_y): f and c multiplied. (B, 3, 3)."""
    out = K.clone()
    out[:, 0, :] = K[:, 0, :] * scale_x
    out[:, 1, :] = K[:, 1, :] * scale_y
    return out


def pool_intrinsics(K: Tensor, factor: int) -> Tensor:
    """Intrinsics of the grid made by ``factor`` x ``factor`` average pooling. (B, 3, 3).

    With pixel centres at integers, coarse pixel i covers fine pixels factor*i .. factor*i + factor - 1,
    centred at x = factor * x' + (factor - 1) / 2; so x' = (x - (factor - 1) / 2) / factor, which
    divides f by ``factor`` and maps c to (c - (factor - 1) / 2) / factor.
    """
    shift = (factor - 1) / 2
    out = K.clone()
    out[:, :2, :] = (K[:, :2, :] - shift * K[:, 2:3, :]) / factor
    return out


def crop_intrinsics(K: Tensor, x0: float, y0: float) -> Tensor:
    """Intrinsics after cropping with top-left corner (x0, y0): c_x -= x0, c_y -= y0. (B, 3, 3)."""
    out = K.clone()
    out[:, 0, 2] = K[:, 0, 2] - x0
    out[:, 1, 2] = K[:, 1, 2] - y0
    return out


#: How a horizontal flip of a W-pixel-wide image moves the principal point: ``"pixel"``,
#: c_x -> W - 1 - c_x (the mirror u -> W - 1 - u of pixel centres at integers, this module's
#: convention), or ``"release"``, c_x -> W - c_x (Self-Mono-SF and the RAFT-MSF release: its
#: augmentations.py, datasets/kitti_raw_monosf.py and the evaluation's ``input_k_l1_flip_aug``).
FlipConvention = Literal["pixel", "release"]
FLIP_CONVENTIONS = ("pixel", "release")


def check_flip_convention(convention: str, name: str = "flip_convention") -> None:
    """Raise ValueError unless ``convention`` is one of :data:`FLIP_CONVENTIONS`."""
    if convention not in FLIP_CONVENTIONS:
        raise ValueError(f"{name} must be one of {', '.join(FLIP_CONVENTIONS)}, got {convention!r}")


def flip_intrinsics(K: Tensor, width: int, convention: FlipConvention = "pixel") -> Tensor:
    """Intrinsics (B, 3, 3) of the horizontally flipped image of width ``width``.

    ``convention="pixel"``: u -> W-1-u, so c_x -> W-1-c_x (pixel centres at integers, exact).
    ``convention="release"``: c_x -> W-c_x, as Self-Mono-SF and the RAFT-MSF release write it
    (the flipped image's principal point then sits one pixel right of the mirror's).
    """
    check_flip_convention(convention, "convention")
    mirror = width - 1 if convention == "pixel" else width
    out = K.clone()
    out[:, 0, 2] = mirror - K[:, 0, 2]
    return out


def pixel_grid(batch: int, height: int, width: int, like: Tensor) -> Tensor:
    """Homogeneous pixel grid (B, 3, H, W): channel 0 = u (column), 1 = v (row), 2 = 1."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    grid = torch.stack([u, v, torch.ones_like(u)], dim=0)
    return grid.unsqueeze(0).expand(batch, 3, height, width)


def disp_to_depth(
    disp: Tensor,
    K: Tensor,
    baseline: float = KITTI_BASELINE_M,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
) -> Tensor:
    """Depth (B, 1, H, W) in metres from width-normalised disparity (B, 1, H, W).

    Z = f_x * b / (disp * W + eps), clamped to [min_depth, max_depth]; W is disp's width and K
    must be the intrinsics of that width.
    """
    width = disp.shape[-1]
    fx = K[:, 0, 0].view(-1, 1, 1, 1)
    return (fx * baseline / (disp * width + DISP_EPS)).clamp(min_depth, max_depth)


def depth_to_disp(depth: Tensor, K: Tensor, baseline: float = KITTI_BASELINE_M) -> Tensor:
    """Width-normalised disparity (B, 1, H, W) from depth (B, 1, H, W): f_x * b / (Z * W)."""
    width = depth.shape[-1]
    fx = K[:, 0, 0].view(-1, 1, 1, 1)
    return fx * baseline / (depth * width)


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """3-D points (B, 3, H, W) in the camera frame: P = Z * K^-1 [u, v, 1]^T."""
    b, _, h, w = depth.shape
    grid = pixel_grid(b, h, w, depth).reshape(b, 3, h * w)
    rays = torch.linalg.solve(K.to(depth.dtype), grid)
    return (rays * depth.reshape(b, 1, h * w)).view(b, 3, h, w)


def project(points: Tensor, K: Tensor, min_depth: float = MIN_DEPTH_M) -> Tensor:
    """Pixel coordinates (B, 2, H, W), x first, of points (B, 3, H, W): pi(K P).

    The division uses max(z, min_depth), so points behind the camera land far away (finite).
    """
    b, _, h, w = points.shape
    projected = torch.bmm(K.to(points.dtype), points.reshape(b, 3, h * w))
    coords = projected[:, :2] / projected[:, 2:3].clamp(min=min_depth)
    return coords.view(b, 2, h, w)


def scene_flow_to_optical_flow(
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = KITTI_BASELINE_M,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
) -> Tensor:
    """Optical flow (B, 2, H, W) in pixels induced by disparity (B, 1, H, W) and scene flow (B, 3, H, W).

    Pure-torch composition of :func:`disp_to_depth`, :func:`backproject` and :func:`project`;
    ``raft_msf.ops.project_scene_flow`` is the fused op with the same result.
    """
    b, _, h, w = disp.shape
    points = backproject(disp_to_depth(disp, K, baseline, min_depth, max_depth), K) + sf
    return project(points, K, min_depth) - pixel_grid(b, h, w, disp)[:, :2]


def disp_after_scene_flow(
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = KITTI_BASELINE_M,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
) -> Tuple[Tensor, Tensor]:
    """Disparity of the moved point, in pixels (the KITTI D2 quantity), and the depth it came from.

    d2 = f_x * b / (Z + s_z), with Z the clamped depth of ``disp`` (as in the Self-Mono-SF
    evaluation, no clamp on Z + s_z; its magnitude is floored at min_depth only to stay finite).
    Returns (disp2_px (B, 1, H, W), depth (B, 1, H, W)).
    """
    depth = disp_to_depth(disp, K, baseline, min_depth, max_depth)
    fx = K[:, 0, 0].view(-1, 1, 1, 1)
    moved = depth + sf[:, 2:3]
    moved = torch.where(moved.abs() < min_depth, torch.full_like(moved, min_depth), moved)
    return fx * baseline / moved, depth
