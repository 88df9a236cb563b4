"""Occlusion masks by forward splatting (Self-Mono-SF ``_adaptive_disocc_detection*``, REFERENCE.md 4.2-4.4).

A pixel of the target view counts as visible when the bilinear forward splat of a map of ones
from the source view, along the source->target flow, deposits more than half a pixel's mass
on it. The flow is clamped to +-2W first; the splatted mass is clamped to [0, 1] and
thresholded (> 0.5). If fewer than half of all pixels in the batch are visible (early
training, wild predictions) the mask becomes all ones (the early-training guard). Masks are
boolean and carry no gradient: everything here runs under ``torch.no_grad``.

* Stereo: :func:`stereo_occlusion_mask` splats the right view into the left view with flow
  (d_r * W, 0) (a right pixel at x sees the point that the left view has at x + d_r * W), so
  the mask marks left pixels that the right camera also sees (O_disp).
* Temporal: :func:`disocclusion_mask` splats frame t+1 into frame t along the backward
  optical flow (or t into t+1 along the forward flow): pixels of the target frame hit by
  some pixel of the other frame.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import ops
from ._utils import check_map

__all__ = [
    "SPLAT_FLOW_CLAMP_WIDTHS",
    "VISIBLE_MASS_THRESHOLD",
    "MIN_VISIBLE_FRACTION",
    "splat_visibility",
    "disocclusion_mask",
    "stereo_occlusion_mask",
]

#: The splatting flow is clamped to +-SPLAT_FLOW_CLAMP_WIDTHS * W pixels (Self-Mono-SF forward_warp).
SPLAT_FLOW_CLAMP_WIDTHS = 2.0
#: A pixel is visible when its splatted mass, clamped to [0, 1], exceeds this (Self-Mono-SF: > 0.5).
VISIBLE_MASS_THRESHOLD = 0.5
#: Below this visible fraction of the whole batch the mask falls back to all ones (Self-Mono-SF: b*h*w/2).
MIN_VISIBLE_FRACTION = 0.5


@torch.no_grad()
def splat_visibility(flow: Tensor) -> Tensor:
    """Raw visibility of the target pixels, without the fallback.

    Args:
        flow: (B, 2, H, W) source->target displacement in pixels of this grid, x first.

    Returns:
        (B, 1, H, W) bool: clamp(splat(ones, clamp(flow, +-2W)), 0, 1) > 0.5.
    """
    check_map(flow, "flow", channels=2)
    limit = SPLAT_FLOW_CLAMP_WIDTHS * flow.shape[-1]
    mass = ops.forward_splat(flow.detach().clamp(-limit, limit)).clamp(0, 1)
    return mass > VISIBLE_MASS_THRESHOLD


@torch.no_grad()
def _with_fallback(visible: Tensor) -> Tensor:
    """All ones when fewer than MIN_VISIBLE_FRACTION of the batch's pixels are visible (no host sync)."""
    fraction = visible.to(torch.float32).mean()
    return torch.where(fraction < MIN_VISIBLE_FRACTION, torch.ones_like(visible), visible)


@torch.no_grad()
def disocclusion_mask(flow: Tensor) -> Tensor:
    """Pixels of the target frame hit by the source frame's forward splat, with the half-batch fallback.

    Args:
        flow: (B, 2, H, W) optical flow from the source frame to the target frame, in pixels
            (use the backward flow t+1 -> t for the mask of frame t).

    Returns:
        (B, 1, H, W) bool, detached.
    """
    return _with_fallback(splat_visibility(flow))


@torch.no_grad()
def stereo_occlusion_mask(disp_right: Tensor) -> Tensor:
    """Left-view pixels visible in the right view (O_disp), with the half-batch fallback.

    Args:
        disp_right: (B, 1, H, W) disparity of the right view as a fraction of the width W
            (the right-view pass's disparity, flipped back).

    Returns:
        (B, 1, H, W) bool for the left view, detached.
    """
    check_map(disp_right, "disp_right", channels=1)
    flow_x = disp_right.detach() * disp_right.shape[-1]
    flow = torch.cat([flow_x, torch.zeros_like(flow_x)], dim=1)
    return _with_fallback(splat_visibility(flow))
