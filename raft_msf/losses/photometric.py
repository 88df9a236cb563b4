"""Photometric distances rho: SSIM (3x3) + L1 (Self-Mono-SF, REFERENCE.md section 4.1) or a soft census.

    rho(I, I~) = (1 - alpha) * sum_c |I - I~| + alpha * mean_c clamp((1 - SSIM) / 2, 0, 1),  alpha = 0.85

SSIM uses 3x3 average pooling (stride 1, no padding) and the standard constants
C1 = 0.01^2, C2 = 0.03^2 for images in [0, 1]; the SSIM map is zero-padded by one pixel, so
the SSIM part of the outermost ring is 0 (Self-Mono-SF / MonoDepth ``_SSIM``).

The census alternative (:func:`census_distance`) is the soft ternary census transform of
UnFlow / Multi-Mono-SF, the usual photometric term of self-supervised optical-flow learners:
on the grey image g (0..255), each pixel's descriptor over a 7x7 window is
t_o = (g(p + o) - g(p)) / sqrt(CENSUS_EPS + (g(p + o) - g(p))^2), and the distance is the mean
over the 48 offsets of (t_o - t~_o)^2 / (CENSUS_HAMMING_EPS + (t_o - t~_o)^2), in [0, 1). It
compares local intensity *orderings*, so it ignores brightness offsets and most gain changes and
keeps a strong gradient on weak, smooth textures. The 3-pixel border where the window does not
fit is 0, like SSIM's one-pixel border.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from ._utils import check_map, check_same_shape

__all__ = [
    "SSIM_C1",
    "SSIM_C2",
    "SSIM_WINDOW",
    "DEFAULT_SSIM_WEIGHT",
    "CENSUS_WINDOW",
    "CENSUS_EPS",
    "CENSUS_HAMMING_EPS",
    "CENSUS_INTENSITY_SCALE",
    "Photometric",
    "PHOTOMETRIC_KINDS",
    "box_mean3",
    "ssim_term",
    "census_distance",
    "photometric_distance",
]

#: SSIM stabilisers for a dynamic range of 1 (Wang et al. 2004: (0.01 L)^2, (0.03 L)^2).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
#: Side of the average-pooling window of the local statistics (Self-Mono-SF ``nn.AvgPool2d(3, 1)``).
SSIM_WINDOW = 3
#: alpha: weight of the SSIM part; the L1 part gets 1 - alpha (Self-Mono-SF ``_ssim_w``).
DEFAULT_SSIM_WEIGHT = 0.85
#: Side of the census window (UnFlow, Multi-Mono-SF: 7).
CENSUS_WINDOW = 7
#: Soft-sign constant of the census descriptor, for grey levels in 0..255 (UnFlow: 0.81 = 0.9^2).
CENSUS_EPS = 0.81
#: Soft Hamming-distance constant (UnFlow: 0.1).
CENSUS_HAMMING_EPS = 0.1
#: Images in [0, 1] are scaled to 0..255 grey levels before the census (the constants assume them).
CENSUS_INTENSITY_SCALE = 255.0

Photometric = Literal["ssim_l1", "census"]
PHOTOMETRIC_KINDS = ("ssim_l1", "census")


def box_mean3(t: Tensor) -> Tensor:
    """3x3 mean, stride 1, no padding: ``F.avg_pool2d(t, 3, stride=1)`` up to float rounding.

    Two separable 3-tap sums of shifted views: ~5-10x faster than avg_pool2d's CPU kernel on
    NCHW maps, forward and backward (the pooling was ~45 % of the loss's time). The release's
    SSIM uses avg_pool2d (``benchmarks/release.py`` keeps it as the baseline).

    Args:
        t: (..., H, W), H, W >= 3.

    Returns:
        (..., H - 2, W - 2).
    """
    rows = t[..., :-2] + t[..., 1:-1] + t[..., 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / (SSIM_WINDOW * SSIM_WINDOW)


def ssim_term(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel, per-channel SSIM dissimilarity clamp((1 - SSIM(x, y)) / 2, 0, 1).

    Args:
        x: (B, C, H, W) image, values in [0, 1]; H, W >= 3.
        y: (B, C, H, W) image of the same shape.

    Returns:
        (B, C, H, W) in [0, 1]: 0 where the local 3x3 statistics agree; the one-pixel border,
        where the 3x3 window does not fit, is 0.
    """
    check_map(x, "x")
    check_same_shape(x, y, "x", "y")
    if x.shape[-2] < SSIM_WINDOW or x.shape[-1] < SSIM_WINDOW:
        raise ValueError(f"ssim_term needs H, W >= {SSIM_WINDOW}, got {tuple(x.shape[-2:])}")

    mu_x = box_mean3(x)
    mu_y = box_mean3(y)
    sigma_x = box_mean3(x * x) - mu_x * mu_x
    sigma_y = box_mean3(y * y) - mu_y * mu_y
    sigma_xy = box_mean3(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    term = ((1 - numerator / denominator) / 2).clamp(0, 1)
    border = SSIM_WINDOW // 2
    return F.pad(term, (border, border, border, border), mode="constant", value=0.0)


def _census_descriptor(image: Tensor) -> Tensor:
    """(B, C, H, W) in [0, 1] -> (B, CENSUS_WINDOW**2, H - 6, W - 6) soft ternary census of the grey image."""
    grey = image.mean(dim=1, keepdim=True) * CENSUS_INTENSITY_SCALE
    radius = CENSUS_WINDOW // 2
    h, w = grey.shape[-2] - 2 * radius, grey.shape[-1] - 2 * radius
    centre = grey[..., radius : radius + h, radius : radius + w]
    offsets = [grey[..., dy : dy + h, dx : dx + w] for dy in range(CENSUS_WINDOW) for dx in range(CENSUS_WINDOW)]
    diff = torch.cat(offsets, dim=1) - centre
    return diff / torch.sqrt(CENSUS_EPS + diff * diff)


def census_distance(x: Tensor, y: Tensor) -> Tensor:
    """Soft census distance of two images (module docstring).

    Args:
        x: (B, C, H, W) image in [0, 1]; H, W >= 7.
        y: (B, C, H, W) image of the same shape.

    Returns:
        (B, 1, H, W) in [0, 1): 0 where the local intensity orderings agree; 0 on the 3-pixel border.
    """
    check_map(x, "x")
    check_same_shape(x, y, "x", "y")
    if x.shape[-2] < CENSUS_WINDOW or x.shape[-1] < CENSUS_WINDOW:
        raise ValueError(f"census_distance needs H, W >= {CENSUS_WINDOW}, got {tuple(x.shape[-2:])}")
    d = _census_descriptor(x) - _census_descriptor(y)
    d2 = d * d
    # The centre offset is 0 in both descriptors; average over the other CENSUS_WINDOW**2 - 1.
    dist = (d2 / (CENSUS_HAMMING_EPS + d2)).sum(dim=1, keepdim=True) / (CENSUS_WINDOW**2 - 1)
    radius = CENSUS_WINDOW // 2
    return F.pad(dist, (radius, radius, radius, radius), mode="constant", value=0.0)


def photometric_distance(x: Tensor, y: Tensor, ssim_weight: float = DEFAULT_SSIM_WEIGHT,
                         kind: Photometric = "ssim_l1") -> Tensor:
    """Per-pixel photometric distance rho(x, y).

    ``"ssim_l1"``: (1 - ssim_weight) * sum_c |x - y| + ssim_weight * mean_c ssim_term(x, y);
    ``"census"``: :func:`census_distance` (``ssim_weight`` unused).

    Args:
        x: (B, C, H, W) image in [0, 1] (RGB: C = 3); H, W >= 3 (>= 7 for the census).
        y: (B, C, H, W) image of the same shape (e.g. a reconstruction of x).
        ssim_weight: alpha in [0, 1].
        kind: ``"ssim_l1"`` (Self-Mono-SF, RAFT-MSF) or ``"census"``.

    Returns:
        (B, 1, H, W) per-pixel distance, >= 0; 0 everywhere for identical images.
    """
    if not 0.0 <= ssim_weight <= 1.0:
        raise ValueError(f"ssim_weight must be in [0, 1], got {ssim_weight}")
    if kind not in PHOTOMETRIC_KINDS:
        raise ValueError(f"photometric kind must be one of {PHOTOMETRIC_KINDS}, got {kind!r}")
    if kind == "census":
        return census_distance(x, y)
    check_map(x, "x")
    check_same_shape(x, y, "x", "y")
    l1 = (x - y).abs().sum(dim=1, keepdim=True)
    ssim = ssim_term(x, y).mean(dim=1, keepdim=True)
    return (1 - ssim_weight) * l1 + ssim_weight * ssim
