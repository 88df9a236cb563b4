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

Splat rule (``splat_rule``): ``"per_tap"`` (default) splats with :func:`raft_msf.ops.forward_splat`,
which drops the bilinear taps that fall outside the map one by one. ``"release"`` uses
:func:`release_rule_splat_mass`, the rule of Self-Mono-SF's forward-warp CUDA kernel
(``models/forwardwarp_package/forward_warp_cuda_kernel.cu``, used unchanged by the RAFT-MSF
release): a source pixel's whole splat is dropped when any of its 4 target pixels lies outside
the map, and the last pixel of the batch is never splatted. Under a purely horizontal flow (the
stereo masks) every source keeps its integer row: the bottom row's own pixels are dropped and
row H - 2 gives it weight 0, so the bottom row of every stereo mask is occluded.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .. import ops
from ._utils import check_map

__all__ = [
    "SPLAT_FLOW_CLAMP_WIDTHS",
    "VISIBLE_MASS_THRESHOLD",
    "MIN_VISIBLE_FRACTION",
    "SPLAT_RULES",
    "SplatRule",
    "check_splat_rule",
    "release_rule_splat_mass",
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

SplatRule = Literal["per_tap", "release"]
#: How taps outside the map are handled: dropped one by one, or the whole splat (Self-Mono-SF's kernel).
SPLAT_RULES = ("per_tap", "release")


def check_splat_rule(splat_rule: str) -> None:
    """Raise ValueError unless ``splat_rule`` is one of :data:`SPLAT_RULES`."""
    if splat_rule not in SPLAT_RULES:
        raise ValueError(f"splat_rule must be one of {SPLAT_RULES}, got {splat_rule!r}")


@torch.no_grad()
def release_rule_splat_mass(flow: Tensor) -> Tensor:
    """Bilinear forward splat of ones under Self-Mono-SF's kernel rule (module docstring).

    Source pixel (u, v) of sample b lands at (x, y) = (u + flow_x, v + flow_y) and adds the
    weights (x0 + 1 - x)(y0 + 1 - y), (x - x0)(y0 + 1 - y), (x0 + 1 - x)(y - y0), (x - x0)(y - y0)
    to the targets (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1), x0 = floor(x),
    y0 = floor(y), only when all four lie in the map (0 <= x < W - 1 and 0 <= y < H - 1);
    otherwise nothing. The pixel with flat index B*H*W - 1 (the last pixel of the last
    sample) never splats: the kernel's loop runs over B*H*W - 1 indices. Non-finite vectors
    are dropped. Accumulated with ``scatter_add_`` (deterministic on CPU). No flow clamp here:
    :func:`splat_visibility` clamps first, as the release's ``forward_warp`` module does.

    Args:
        flow: (B, 2, H, W) displacement in pixels, x first.

    Returns:
        (B, 1, H, W) splatted mass, flow's dtype.
    """
    check_map(flow, "flow", channels=2)
    b, _, h, w = flow.shape
    mass = flow.new_zeros(b * h * w)
    if h < 2 or w < 2:
        return mass.view(b, 1, h, w)  # no 2 x 2 footprint fits: nothing is splatted
    rows = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, h, 1)
    cols = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, w)
    x = cols + flow[:, 0]
    y = rows + flow[:, 1]
    finite = torch.isfinite(x) & torch.isfinite(y)
    x = torch.where(finite, x, torch.full_like(x, -1.0))  # -1: outside, dropped below
    y = torch.where(finite, y, torch.full_like(y, -1.0))
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    keep = (x0 >= 0) & (x0 <= w - 2) & (y0 >= 0) & (y0 <= h - 2)
    keep[-1, -1, -1] = False
    keep = keep.to(flow.dtype)
    sample = torch.arange(b, device=flow.device).view(b, 1, 1) * (h * w)
    # a dropped pixel adds weight 0 around its sample's first pixel (cheaper than gathering the kept ones)
    corner = (sample + torch.where(keep > 0, y0 * w + x0, torch.zeros_like(x0)).long()).reshape(-1)
    left, right = (x0 + 1 - x) * keep, (x - x0) * keep
    top, bottom = y0 + 1 - y, y - y0
    for offset, weight in ((0, left * top), (1, right * top), (w, left * bottom), (w + 1, right * bottom)):
        mass.scatter_add_(0, corner + offset, weight.reshape(-1))
    return mass.view(b, 1, h, w)


@torch.no_grad()
def splat_visibility(flow: Tensor, splat_rule: SplatRule = "per_tap") -> Tensor:
    """Raw visibility of the target pixels, without the fallback.

    Args:
        flow: (B, 2, H, W) source->target displacement in pixels of this grid, x first.
        splat_rule: ``"per_tap"`` (:func:`raft_msf.ops.forward_splat`) or ``"release"``
            (:func:`release_rule_splat_mass`).

    Returns:
        (B, 1, H, W) bool: clamp(splat(ones, clamp(flow, +-2W)), 0, 1) > 0.5.
    """
    check_map(flow, "flow", channels=2)
    check_splat_rule(splat_rule)
    limit = SPLAT_FLOW_CLAMP_WIDTHS * flow.shape[-1]
    clamped = flow.detach().clamp(-limit, limit)
    mass = ops.forward_splat(clamped) if splat_rule == "per_tap" else release_rule_splat_mass(clamped)
    return mass.clamp(0, 1) > VISIBLE_MASS_THRESHOLD


@torch.no_grad()
def _with_fallback(visible: Tensor) -> Tensor:
    """All ones when fewer than MIN_VISIBLE_FRACTION of the batch's pixels are visible (no host sync)."""
    fraction = visible.to(torch.float32).mean()
    return torch.where(fraction < MIN_VISIBLE_FRACTION, torch.ones_like(visible), visible)


@torch.no_grad()
def disocclusion_mask(flow: Tensor, splat_rule: SplatRule = "per_tap") -> Tensor:
    """Pixels of the target frame hit by the source frame's forward splat, with the half-batch fallback.

    Args:
        flow: (B, 2, H, W) optical flow from the source frame to the target frame, in pixels
            (use the backward flow t+1 -> t for the mask of frame t).
        splat_rule: see :func:`splat_visibility`.

    Returns:
        (B, 1, H, W) bool, detached.
    """
    return _with_fallback(splat_visibility(flow, splat_rule))


@torch.no_grad()
def stereo_occlusion_mask(disp_right: Tensor, splat_rule: SplatRule = "per_tap") -> Tensor:
    """Left-view pixels visible in the right view (O_disp), with the half-batch fallback.

    Args:
        disp_right: (B, 1, H, W) disparity of the right view as a fraction of the width W
            (the right-view pass's disparity, flipped back).
        splat_rule: see :func:`splat_visibility`.

    Returns:
        (B, 1, H, W) bool for the left view, detached.
    """
    check_map(disp_right, "disp_right", channels=1)
    flow_x = disp_right.detach() * disp_right.shape[-1]
    flow = torch.cat([flow_x, torch.zeros_like(flow_x)], dim=1)
    return _with_fallback(splat_visibility(flow, splat_rule))
