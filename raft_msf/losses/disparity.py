"""Stereo disparity loss of one left image (Self-Mono-SF ``depth_loss_left_img``, REFERENCE.md 4.2).

    I~_l(u, v) = I_r(u - d_l(u, v) * S, v)                           (bilinear, zero outside)
    photometric = mean over O_disp of rho(I_l, I~_l)
    smoothness  = mean of S_pix(d_l, I_l)                             (beta = 10)

Decision, W versus W - 1 (``stereo_shift``): Self-Mono-SF and the RAFT-MSF release shift by
S = W - 1 pixels per unit of d here (they sample at linspace(0, 1, W) - d in normalised
coordinates) while their depth formula and their occlusion splat use d * W. By default
(``"width"``) this package uses S = W everywhere (DESIGN.md: disparity in pixels = d * W), so
the stereo reconstruction, the occlusion mask and the depth Z = f_x b / (d W) describe the same
geometry; ``"width_minus_one"`` is the release. The difference is a factor (W - 1) / W, i.e.
0.1 % at W = 832.

Decision, out-of-view matches (``out_of_image``): by default (``"exclude"``) left pixels whose
match u - d * S leaves the right image (some bilinear tap outside) are left out of the mean,
besides O_disp. The release (``"zero"``) keeps them wherever O_disp says visible, with their
zero-padded samples (the taps outside the image count as 0: plain ``grid_sample`` zero padding,
the release's stereo term has no validity mask); O_disp (a bilinear splat of the right view)
does not always agree with the sampling footprint at the borders. The scene-flow loss makes the
same choice (see :mod:`raft_msf.losses.scene_flow`).

The function returns the two terms unweighted; :class:`raft_msf.losses.SelfSupSceneFlowLoss`
applies lambda_d_sm = 0.1 (and the optional per-iteration divisor).
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .. import ops
from ..geometry import pixel_grid
from ._utils import OutOfImage, check_map, check_mask, check_out_of_image, check_same_shape, masked_mean
from .photometric import DEFAULT_SSIM_WEIGHT, photometric_distance
from .smoothness import DEFAULT_SMOOTH_BETA, edge_aware_smoothness

__all__ = ["StereoShift", "STEREO_SHIFTS", "check_stereo_shift", "DisparityLossTerms", "reconstruct_left_from_right",
           "disparity_loss"]

StereoShift = Literal["width", "width_minus_one"]
#: Pixels of stereo shift per unit of width-normalised disparity: W (this package) or W - 1 (the release).
STEREO_SHIFTS = ("width", "width_minus_one")


def check_stereo_shift(stereo_shift: str) -> None:
    """Raise ValueError unless ``stereo_shift`` is one of :data:`STEREO_SHIFTS`."""
    if stereo_shift not in STEREO_SHIFTS:
        raise ValueError(f"stereo_shift must be one of {STEREO_SHIFTS}, got {stereo_shift!r}")


class DisparityLossTerms(NamedTuple):
    """Unweighted terms of the stereo loss of one left image (0-dim tensors)."""

    photometric: Tensor
    smoothness: Tensor


def reconstruct_left_from_right(img_right: Tensor, disp_left: Tensor,
                                stereo_shift: StereoShift = "width") -> Tuple[Tensor, Tensor]:
    """Left image rebuilt from the right image by the left disparity: I_r(u - d_l * S, v).

    Args:
        img_right: (B, C, H, W) right image (or any right-view map).
        disp_left: (B, 1, H, W) left disparity as a fraction of the width W.
        stereo_shift: S = W (``"width"``) or W - 1 (``"width_minus_one"``, the release).

    Returns:
        samples (B, C, H, W): bilinear (align_corners=True pixel semantics), zero-padded;
        differentiable in both inputs.
        inside (B, 1, H, W) bool: the match and all its bilinear taps lie in the right image.
    """
    check_map(img_right, "img_right")
    check_map(disp_left, "disp_left", channels=1)
    check_same_shape(img_right, disp_left, "img_right", "disp_left", dims="bhw")
    check_stereo_shift(stereo_shift)
    b, _, h, w = disp_left.shape
    shift = w if stereo_shift == "width" else w - 1
    grid = pixel_grid(b, h, w, disp_left)
    coords = torch.cat([grid[:, 0:1] - disp_left * shift, grid[:, 1:2]], dim=1)
    samples, inside = ops.bilinear_sample(img_right, coords)
    return samples, inside.bool()


def disparity_loss(
    img_left: Tensor,
    img_right: Tensor,
    disp_left: Tensor,
    occ_left: Optional[Tensor],
    ssim_weight: float = DEFAULT_SSIM_WEIGHT,
    smooth_beta: float = DEFAULT_SMOOTH_BETA,
    stereo_shift: StereoShift = "width",
    out_of_image: OutOfImage = "exclude",
) -> DisparityLossTerms:
    """Stereo photometric and smoothness terms for one left image.

    Args:
        img_left: (B, 3, H, W) left image in [0, 1].
        img_right: (B, 3, H, W) right image of the same instant.
        disp_left: (B, 1, H, W) predicted left disparity (fraction of W).
        occ_left: (B, 1, H, W) bool, left pixels visible in the right view
            (:func:`raft_msf.losses.occlusion.stereo_occlusion_mask`); ``None``: no stereo mask
            (every pixel, or every in-image match with ``out_of_image="exclude"``).
        ssim_weight: alpha of rho.
        smooth_beta: edge sensitivity of the smoothness weights.
        stereo_shift: pixels per unit of disparity, W or W - 1 (module docstring).
        out_of_image: ``"exclude"`` leaves pixels whose match leaves the right image out of the
            mean; ``"zero"`` keeps them with their zero-padded samples (module docstring).

    Returns:
        DisparityLossTerms(photometric, smoothness), 0-dim tensors.
    """
    check_map(img_left, "img_left", channels=3)
    check_same_shape(img_left, img_right, "img_left", "img_right")
    check_out_of_image(out_of_image)
    recon, inside = reconstruct_left_from_right(img_right, disp_left, stereo_shift)
    used = inside if out_of_image == "exclude" else torch.ones_like(inside)
    if occ_left is not None:
        check_mask(occ_left, img_left, "occ_left")
        used = used & occ_left
    photometric = masked_mean(photometric_distance(img_left, recon, ssim_weight), used)
    return DisparityLossTerms(photometric, edge_aware_smoothness(disp_left, img_left, smooth_beta))
