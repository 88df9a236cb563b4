"""Photometric distance rho: SSIM (3x3) + L1, as in Self-Mono-SF (REFERENCE.md section 4.1).

    rho(I, I~) = (1 - alpha) * sum_c |I - I~| + alpha * mean_c clamp((1 - SSIM) / 2, 0, 1),  alpha = 0.85

SSIM uses 3x3 average pooling (stride 1, no padding) and the standard constants
C1 = 0.01^2, C2 = 0.03^2 for images in [0, 1]; the SSIM map is zero-padded by one pixel, so
the SSIM part of the outermost ring is 0 (Self-Mono-SF / MonoDepth ``_SSIM``).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from ._utils import check_map, check_same_shape

__all__ = ["SSIM_C1", "SSIM_C2", "SSIM_WINDOW", "DEFAULT_SSIM_WEIGHT", "ssim_term", "photometric_distance"]

#: SSIM stabilisers for a dynamic range of 1 (Wang et al. 2004: (0.01 L)^2, (0.03 L)^2).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
#: Side of the average-pooling window of the local statistics (Self-Mono-SF ``nn.AvgPool2d(3, 1)``).
SSIM_WINDOW = 3
#: alpha: weight of the SSIM part; the L1 part gets 1 - alpha (Self-Mono-SF ``_ssim_w``).
DEFAULT_SSIM_WEIGHT = 0.85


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

    def pool(t: Tensor) -> Tensor:
        # 3x3 mean, stride 1, no padding (= F.avg_pool2d(t, 3, stride=1) up to float rounding), as
        # two separable 3-tap sums of shifted views: ~5-10x faster than avg_pool2d's CPU kernel on
        # NCHW maps, forward and backward (the pooling was ~45 % of the loss's time).
        rows = t[..., :-2] + t[..., 1:-1] + t[..., 2:]
        return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / (SSIM_WINDOW * SSIM_WINDOW)

    mu_x = pool(x)
    mu_y = pool(y)
    sigma_x = pool(x * x) - mu_x * mu_x
    sigma_y = pool(y * y) - mu_y * mu_y
    sigma_xy = pool(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    term = ((1 - numerator / denominator) / 2).clamp(0, 1)
    border = SSIM_WINDOW // 2
    return F.pad(term, (border, border, border, border), mode="constant", value=0.0)


def photometric_distance(x: Tensor, y: Tensor, ssim_weight: float = DEFAULT_SSIM_WEIGHT) -> Tensor:
    """rho(x, y) = (1 - ssim_weight) * sum_c |x - y| + ssim_weight * mean_c ssim_term(x, y).

    Args:
        x: (B, C, H, W) image in [0, 1] (RGB: C = 3); H, W >= 3.
        y: (B, C, H, W) image of the same shape (e.g. a reconstruction of x).
        ssim_weight: alpha in [0, 1].

    Returns:
        (B, 1, H, W) per-pixel distance, >= 0; 0 everywhere for identical images.
    """
    if not 0.0 <= ssim_weight <= 1.0:
        raise ValueError(f"ssim_weight must be in [0, 1], got {ssim_weight}")
    check_map(x, "x")
    check_same_shape(x, y, "x", "y")
    l1 = (x - y).abs().sum(dim=1, keepdim=True)
    ssim = ssim_term(x, y).mean(dim=1, keepdim=True)
    return (1 - ssim_weight) * l1 + ssim_weight * ssim
