"""Scene flow for an image pair: resize to the network size, run, optionally flip-post-process, resize back.

:func:`predict` is the one-call API (used by ``raft-msf infer``); :func:`flip_postprocess` is
the blend of REFERENCE.md §7.4, shared with the evaluation code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .geometry import (
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    FlipConvention,
    check_flip_convention,
    disp_to_depth,
    flip_intrinsics,
    scale_intrinsics,
)
from .model import RAFTMSF
from .model.frozen import as_inference_model
from .ops import project_scene_flow

__all__ = ["Prediction", "predict", "flip_postprocess", "flip_ramp_masks", "flip_back"]

ImageLike = Union[np.ndarray, Tensor]


@dataclass
class Prediction:
    """Estimates at the input resolution, as numpy float32 arrays.

    Unbatched input (H x W x 3 arrays or (3, H, W) tensors) gives the shapes below; batched
    (B, 3, H, W) tensors give the same with a leading B axis.

    disparity_px: (H, W) disparity of image 1 in input pixels (= disp * W).
    disparity: (H, W) disparity as a fraction of the width (the network's quantity).
    depth_m: (H, W) depth of image 1 in metres, clamped to [MIN_DEPTH_M, MAX_DEPTH_M].
    optical_flow_px: (H, W, 2) induced optical flow 1 -> 2 in input pixels, (u, v).
    scene_flow_m: (H, W, 3) scene flow 1 -> 2 in metres, camera frame of image 1 (x right, y down, z forward).
    """

    disparity_px: np.ndarray
    disparity: np.ndarray
    depth_m: np.ndarray
    optical_flow_px: np.ndarray
    scene_flow_m: np.ndarray


# ---- flip post-processing ------------------------------------------------------------------
def flip_ramp_masks(width: int, like: Tensor) -> Tuple[Tensor, Tensor]:
    """(m_l, m_r), each (1, 1, 1, W): m_l = 1 - clamp(20 (x - 0.05), 0, 1) on x = linspace(0, 1, W), m_r = flip(m_l)."""
    x = torch.linspace(0.0, 1.0, width, dtype=like.dtype, device=like.device)
    m_l = 1.0 - torch.clamp(20.0 * (x - 0.05), 0.0, 1.0)
    m_l = m_l.view(1, 1, 1, width)
    return m_l, torch.flip(m_l, dims=[3])


def flip_postprocess(l: Tensor, r_flipped_back: Tensor) -> Tensor:
    """Blend a prediction with the one on the flipped image (REFERENCE.md §7.4).

    Args:
        l: (B, C, H, W) prediction on the image.
        r_flipped_back: (B, C, H, W) prediction on the horizontally flipped image, flipped back
            (scene flow with its x component negated, see :func:`flip_back`).

    Returns:
        m_r * l + m_l * r + (1 - m_l - m_r) * (l + r) / 2: the leftmost 5 % of columns take the
        flipped prediction, the rightmost 5 % the plain one, linear ramps over the next 5 %,
        the average elsewhere.
    """
    if l.shape != r_flipped_back.shape:
        raise ValueError(f"l and r_flipped_back must have the same shape, got {tuple(l.shape)} and {tuple(r_flipped_back.shape)}")
    m_l, m_r = flip_ramp_masks(l.shape[-1], l)
    return m_r * l + m_l * r_flipped_back + (1.0 - m_l - m_r) * 0.5 * (l + r_flipped_back)


def flip_back(disp: Tensor, sf: Tensor) -> Tuple[Tensor, Tensor]:
    """Undo a horizontal flip of the input: flip disp (B, 1, H, W) and sf (B, 3, H, W) back, negate sf's x."""
    sf = torch.flip(sf, dims=[3])
    return torch.flip(disp, dims=[3]), torch.cat([-sf[:, :1], sf[:, 1:]], dim=1)


# predict() has a keyword argument of the same name as the blend.
_blend_flipped = flip_postprocess


# ---- input handling ------------------------------------------------------------------------
def _image_to_tensor(image: ImageLike, name: str) -> Tuple[Tensor, bool]:
    """(B, 3, H, W) float32 in [0, 1] and whether the input was batched."""
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise ValueError(f"{name} must be a uint8 H x W x 3 RGB array, got dtype {image.dtype} "
                             "(convert 16-bit or float images to uint8, or pass a float tensor in [0, 1])")
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{name} must be a uint8 H x W x 3 RGB array, got shape {image.shape} "
                             "(grayscale images are not supported: stack to 3 channels)")
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
        return tensor.unsqueeze(0), False
    if isinstance(image, Tensor):
        if not image.is_floating_point():
            raise ValueError(f"{name} tensor must be floating point in [0, 1], got dtype {image.dtype}")
        batched = image.dim() == 4
        if image.dim() not in (3, 4) or image.shape[-3] != 3:
            raise ValueError(f"{name} tensor must be (3, H, W) or (B, 3, H, W), got shape {tuple(image.shape)}")
        if image.numel() and (float(image.min()) < -1e-3 or float(image.max()) > 1.0 + 1e-3):
            raise ValueError(f"{name} tensor values must be in [0, 1], got range [{float(image.min()):.3g}, {float(image.max()):.3g}]")
        return (image if batched else image.unsqueeze(0)).float(), batched
    raise ValueError(f"{name} must be a uint8 numpy array (H, W, 3) or a float tensor, got {type(image).__name__}")


def _intrinsics_to_tensor(K, batch: int) -> Tensor:
    if isinstance(K, np.ndarray):
        K = torch.from_numpy(np.asarray(K, dtype=np.float64))
    elif not isinstance(K, Tensor):
        try:
            K = torch.tensor(K, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"K must be a 3x3 or (B, 3, 3) intrinsics matrix, got {type(K).__name__}") from exc
    K = K.detach().to("cpu", torch.float32)
    if K.shape == (3, 3):
        K = K.unsqueeze(0).expand(batch, 3, 3)
    if K.dim() != 3 or K.shape[1:] != (3, 3) or K.shape[0] != batch:
        raise ValueError(f"K must be 3x3 or ({batch}, 3, 3) for {batch} image pair(s), got shape {tuple(K.shape)}")
    if not torch.isfinite(K).all():
        raise ValueError("K must be finite")
    if not bool((K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()):
        raise ValueError(f"K must have positive focal lengths, got f_x={K[:, 0, 0].tolist()}, f_y={K[:, 1, 1].tolist()}")
    return K.contiguous()


def _resize(x: Tensor, size: Sequence[int]) -> Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


def _scale_for_resize(K: Tensor, src: Sequence[int], dst: Sequence[int]) -> Tensor:
    # Plain multiplication by the size ratio (geometry convention).
    return scale_intrinsics(K, dst[1] / src[1], dst[0] / src[0])


# ---- predict -------------------------------------------------------------------------------
def predict(
    model: RAFTMSF,
    image1: ImageLike,
    image2: ImageLike,
    K,
    *,
    size: Optional[Tuple[int, int]] = (256, 832),
    flip_postprocess: bool = False,
    flip_convention: FlipConvention = "pixel",
    baseline: Optional[float] = None,
    iters: Optional[int] = None,
) -> Prediction:
    """Depth, scene flow and optical flow from image1 to image2.

    Args:
        model: a RAFTMSF (run as its frozen snapshot, :func:`raft_msf.model.optimize`, made for
            this call in eval mode; its mode is restored), an :class:`~raft_msf.model.InferenceModel`
            (pass ``optimize(model)`` to reuse one snapshot over many calls), or ``torch.compile(model)``
            of a RAFTMSF (faster after its first call per input size); run under torch.inference_mode.
        image1, image2: uint8 H x W x 3 RGB arrays (cv2.imread gives BGR: convert first), or float
            tensors (3, H, W) / (B, 3, H, W) in [0, 1]; both the same size.
        K: 3x3 (or (B, 3, 3)) intrinsics of the ORIGINAL image size.
        size: network input (height, width), multiples of 8; images are resized there (bilinear,
            align_corners=True) with K scaled. None runs at the input size (must be multiples of 8).
        flip_postprocess: also run on the horizontally flipped pair (flipped K) and blend
            (:func:`flip_postprocess`); twice the cost.
        flip_convention: principal point of the flipped pair (:func:`raft_msf.geometry.flip_intrinsics`):
            ``"pixel"``, W - 1 - c_x, or ``"release"``, W - c_x (the release's ``input_k_l1_flip_aug``).
        baseline: metres per unit of the network's disparity; the network runs with the
            baseline of its config, and a different value here rescales depth and scene flow by
            baseline / model.config.baseline (optical flow unchanged up to the depth clamp).
            None: the model's (0.54 for KITTI-trained weights).
        iters: recurrent updates (default: the model's config).

    Returns:
        :class:`Prediction` at the input resolution; disparity and scene flow from the last
        iteration are upsampled bilinearly (align_corners=True, values unchanged: both are
        resolution invariant), then depth and optical flow are computed with the original K.
    """
    x1, batched1 = _image_to_tensor(image1, "image1")
    x2, batched2 = _image_to_tensor(image2, "image2")
    if x1.shape != x2.shape:
        raise ValueError(f"image1 and image2 must have the same size, got {tuple(x1.shape[-3:])} and {tuple(x2.shape[-3:])}"
                         + ("" if x1.shape[0] == x2.shape[0] else f" with batches {x1.shape[0]} and {x2.shape[0]}"))
    batched = batched1 or batched2
    check_flip_convention(flip_convention)
    b, _, height, width = x1.shape
    K_in = _intrinsics_to_tensor(K, b)
    net_size = (height, width) if size is None else (int(size[0]), int(size[1]))
    if net_size[0] <= 0 or net_size[1] <= 0 or net_size[0] % 8 or net_size[1] % 8:
        raise ValueError(f"size must be (height, width) with positive multiples of 8, got {net_size}"
                         + (" (the input size; pass size=)" if size is None else ""))
    model_baseline = float(model.config.baseline)
    baseline = model_baseline if baseline is None else float(baseline)
    if not baseline > 0:
        raise ValueError(f"baseline must be positive (metres), got {baseline}")

    try:
        device = next(model.parameters()).device
    except StopIteration:
        device = torch.device("cpu")
    was_training = model.training
    model.eval()
    try:
        net = as_inference_model(model, net_size, 2 * b if flip_postprocess else b)  # packed for this call's shape
        with torch.inference_mode():
            x1n = _resize(x1.to(device), net_size)
            x2n = _resize(x2.to(device), net_size)
            K_net = _scale_for_resize(K_in, (height, width), net_size).to(device)
            if flip_postprocess:
                # Plain and flipped pairs in one batch (eval mode: no batch statistics are shared).
                K_flip = flip_intrinsics(K_net, net_size[1], flip_convention)
                out = net(torch.cat([x1n, torch.flip(x1n, dims=[3])]), torch.cat([x2n, torch.flip(x2n, dims=[3])]),
                          torch.cat([K_net, K_flip]), iters=iters, final_only=True)
                disp_r, sf_r = flip_back(out.disp[-1][b:], out.sf[-1][b:])
                disp = _blend_flipped(out.disp[-1][:b], disp_r)
                sf = _blend_flipped(out.sf[-1][:b], sf_r)
            else:
                out = net(x1n, x2n, K_net, iters=iters, final_only=True)
                disp, sf = out.disp[-1], out.sf[-1]
            disp = _resize(disp.float(), (height, width)).cpu()
            sf = _resize(sf.float(), (height, width)).cpu() * (baseline / model_baseline)
            depth = disp_to_depth(disp, K_in, baseline, MIN_DEPTH_M, MAX_DEPTH_M)
            flow = project_scene_flow(disp, sf, K_in, baseline, MIN_DEPTH_M, MAX_DEPTH_M)[1]
    finally:
        model.train(was_training)

    def to_np(t: Tensor) -> np.ndarray:
        arr = t.permute(0, 2, 3, 1).numpy().astype(np.float32)  # (B, H, W, C)
        return arr if batched else arr[0]

    disp_np = to_np(disp)[..., 0]
    return Prediction(
        disparity_px=disp_np * np.float32(width),
        disparity=disp_np,
        depth_m=to_np(depth)[..., 0],
        optical_flow_px=to_np(flow),
        scene_flow_m=to_np(sf),
    )
