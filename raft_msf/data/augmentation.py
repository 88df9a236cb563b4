"""Batch augmentation for self-supervised scene-flow training (Self-Mono-SF ``Augmentation_SceneFlow``).

Applied to a collated batch (any device, under ``torch.no_grad``): four images ``l1, l2, r1, r2``
of shape (B, 3, H, W) in [0, 1] and intrinsics ``K_l, K_r`` (B, 3, 3). Every sample draws its own
parameters and its four images share them (so the stereo and temporal geometry is preserved).

Geometric (REFERENCE.md §6.4): scale s ~ U(scale_range); crop of floor(H·s) x floor(W·s)
centred on the image and shifted by t_x ~ U[-1, 1]·min(1 - s, max_translation)·0.5·W (t_y with
H); no rotation; then a resize to ``output_size``. Crop and resize are ONE bilinear resampling
(``F.grid_sample``, ``align_corners=True`` normalisation, i.e. pixel centres at integers):

    output pixel u' samples source u = x0 + u' / s_x        (v likewise with y0, s_y)

with (x0, y0) the (sub-pixel) crop start and s_x = W_out / floor(W·s) the field's resize factor
("f and c divided by intermediate/resize"). The intrinsics follow the same map exactly,
K' = scale(crop(K, x0, y0), s_x, s_y), so a 3-D point projected with K' lands where the
resampled image shows it (tested). With ``exact_corners=True`` the factor is
(W_out - 1) / (floor(W·s) - 1) instead, so the first and last output pixels sit exactly on the
first and last crop pixels (align_corners=True resize of the crop); K is again exactly
consistent. The two differ by < 0.5 px at the image border.

``geometry="release"`` reproduces the RAFT-MSF release's (and Self-Mono-SF's) sampling instead
(augmentations.py ``Augmentation_ScaleCrop``). Its intrinsics describe the map

    output pixel u' <-> source u = x_r + u' / s_x,   x_r = x0 + 1 / (2 s_x)

(it centres the resized grid at (W_out - 1)/2 but the crop at W/2 + t_x, a half output pixel
right of the field's crop start), while its images are sampled through a normalisation by W
that ``grid_sample(align_corners=True)`` undoes with W - 1: they show source u·(W - 1)/W. The
images therefore lag their intrinsics by u/W source pixels, from 0 at the left edge to almost
1 px at the right (v/H likewise); ``aug_offset``/``aug_resize`` report the intrinsics' map.
That grid never leaves the image (its first sample is at >= (W - 1)/(2 W s_x) > 0, its last at
<= (W - 1)(1 - 1/(2 W s_x)) < W - 1, since x0 >= 0 and x0 + floor(W·s) <= W), so the release's
zero padding and the border padding here give the same images. ``exact_corners`` has no meaning
there and must stay False.

The translation bound guarantees the nominal crop [x0, x0 + floor(W·s) - 1] lies inside the
image ((W - floor(W·s))/2 >= (1 - s)·W/2 >= |t_x|), so nothing needs resampling; the start is
still clamped as a guard. When the crop is upsampled (floor(W·s) < W_out) the last output column
may sample up to 1 px past the crop end; ``padding_mode="border"`` covers it.

Photometric (same parameters for the four images of a sample): gamma ~ U(gamma_range)
(img ** gamma), brightness x U(brightness_range), per-channel colour x U(color_range), clip to
[0, 1]. Applied with probability ``photometric_prob`` to the whole batch (one coin per batch,
as Self-Mono-SF) by default, or per sample with ``photometric_per_sample=True``.

Determinism: all random numbers come from the ``generator`` argument (a CPU
``torch.Generator``) in a fixed order, whatever the batch's device.

``resize_only`` / :class:`ResizeOnly` is the validation/evaluation transform
(``Augmentation_Resize_Only``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Literal, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import geometry

__all__ = [
    "AugmentationParams",
    "SceneFlowAugmentation",
    "ResizeOnly",
    "resize_only",
    "resample_crop",
    "IMAGE_KEYS",
    "GEOMETRIES",
    "Geometry",
]

IMAGE_KEYS = ("l1", "l2", "r1", "r2")
K_KEYS = ("K_l", "K_r")
#: Crop-and-resize geometry: images and intrinsics on one map ("consistent"), or the release's
#: sampling grid and intrinsics ("release"; module docstring).
Geometry = Literal["consistent", "release"]
GEOMETRIES = ("consistent", "release")


@dataclass
class AugmentationParams:
    """Per-sample parameters (CPU float64 tensors): crop start, resize factors, photometric values.

    ``offset``/``resize`` are the map the intrinsics follow, ``image_offset``/``image_resize`` the
    one the images are sampled with (the same tensors, except with ``geometry="release"``).
    """

    scale: Tensor  # (B,) s
    crop_size: Tensor  # (B, 2) (h_s, w_s) = floor(H·s), floor(W·s)
    offset: Tensor  # (B, 2) (x0, y0) crop start in source pixels (sub-pixel)
    resize: Tensor  # (B, 2) (s_x, s_y): output pixel u' = s_x·(u - x0)
    photometric: Tensor  # (B,) bool: photometric augmentation applied
    gamma: Tensor  # (B,)
    brightness: Tensor  # (B,)
    color: Tensor  # (B, 3)
    image_offset: Tensor  # (B, 2) start of the images' sampling map
    image_resize: Tensor  # (B, 2) its resize factors


def _uniform(lo: float, hi: float, shape: Tuple[int, ...], generator: Optional[torch.Generator]) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=generator, dtype=torch.float64)


def _check_range(name: str, rng: Sequence[float], positive: bool = True) -> Tuple[float, float]:
    lo, hi = float(rng[0]), float(rng[1])
    if not lo <= hi or (positive and lo <= 0):
        raise ValueError(f"{name} must be (low, high) with {'0 < ' if positive else ''}low <= high, got {tuple(rng)}")
    return lo, hi


def _check_batch(batch: Dict[str, Tensor], keys: Sequence[str] = IMAGE_KEYS) -> Tuple[int, int, int]:
    for key in tuple(keys) + K_KEYS:
        if key not in batch:
            raise KeyError(f"augmentation batch is missing {key!r} (expected keys {tuple(keys) + K_KEYS})")
    shape = tuple(batch[keys[0]].shape)
    for key in keys:
        t = batch[key]
        if t.dim() != 4 or t.shape[1] != 3 or tuple(t.shape) != shape:
            raise ValueError(f"batch[{key!r}] must be (B, 3, H, W) like batch[{keys[0]!r}] {shape}, got {tuple(t.shape)}")
    b, _, h, w = shape
    for key in K_KEYS:
        if tuple(batch[key].shape) != (b, 3, 3):
            raise ValueError(f"batch[{key!r}] must be (B, 3, 3) = ({b}, 3, 3), got {tuple(batch[key].shape)}")
    if h < 2 or w < 2:
        raise ValueError(f"images must be at least 2x2, got {h}x{w}")
    return b, h, w


def resample_crop(images: Tensor, offset: Tensor, resize: Tensor, output_size: Tuple[int, int]) -> Tensor:
    """One bilinear resampling: output pixel (u', v') samples source (x0 + u'/s_x, y0 + v'/s_y).

    images (B, C, H, W); offset (B, 2) (x0, y0) and resize (B, 2) (s_x, s_y) in source pixels
    with centres at integers; border padding. Returns (B, C, H_out, W_out).
    """
    b, _, h, w = images.shape
    h_out, w_out = output_size
    dtype = torch.float64
    offset = offset.to(dtype)
    resize = resize.to(dtype)
    us = torch.arange(w_out, dtype=dtype)
    vs = torch.arange(h_out, dtype=dtype)
    src_u = offset[:, 0:1] + us.unsqueeze(0) / resize[:, 0:1]  # (B, W_out)
    src_v = offset[:, 1:2] + vs.unsqueeze(0) / resize[:, 1:2]  # (B, H_out)
    gx = (2.0 * src_u / (w - 1) - 1.0).view(b, 1, w_out).expand(b, h_out, w_out)
    gy = (2.0 * src_v / (h - 1) - 1.0).view(b, h_out, 1).expand(b, h_out, w_out)
    grid = torch.stack([gx, gy], dim=-1).to(device=images.device, dtype=images.dtype)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=True)


class SceneFlowAugmentation(nn.Module):
    """Self-Mono-SF training augmentation of a batch dict (see module docstring).

    ``forward(batch, generator=None)`` takes a dict with ``l1, l2, r1, r2`` (B, 3, H, W) and
    ``K_l, K_r`` (B, 3, 3) and returns a new dict: those keys replaced by the augmented
    (B, 3, H_out, W_out) images and their intrinsics, other keys passed through, plus
    ``aug_size`` (B, 2) int64 (H_out, W_out), ``aug_offset`` (B, 2) (x0, y0), ``aug_resize``
    (B, 2) (s_x, s_y) and ``aug_photometric`` (B,) bool.
    """

    def __init__(
        self,
        output_size: Tuple[int, int] = (256, 832),
        scale_range: Tuple[float, float] = (0.93, 1.0),
        max_translation: float = 0.07,
        photometric_prob: float = 0.5,
        gamma_range: Tuple[float, float] = (0.8, 1.2),
        brightness_range: Tuple[float, float] = (0.5, 2.0),
        color_range: Tuple[float, float] = (0.8, 1.2),
        photometric_per_sample: bool = False,
        exact_corners: bool = False,
        geometry: Geometry = "consistent",
    ) -> None:
        super().__init__()
        self.output_size = (int(output_size[0]), int(output_size[1]))
        if min(self.output_size) < 2:
            raise ValueError(f"output_size must be at least 2x2, got {output_size}")
        self.scale_range = _check_range("scale_range", scale_range)
        if self.scale_range[1] > 1.0:
            raise ValueError(f"scale_range must lie in (0, 1] (the crop is a fraction of the image), got {scale_range}")
        if max_translation < 0:
            raise ValueError(f"max_translation must be >= 0, got {max_translation}")
        self.max_translation = float(max_translation)
        if not 0.0 <= photometric_prob <= 1.0:
            raise ValueError(f"photometric_prob must be in [0, 1], got {photometric_prob}")
        self.photometric_prob = float(photometric_prob)
        self.gamma_range = _check_range("gamma_range", gamma_range)
        self.brightness_range = _check_range("brightness_range", brightness_range)
        self.color_range = _check_range("color_range", color_range)
        self.photometric_per_sample = bool(photometric_per_sample)
        self.exact_corners = bool(exact_corners)
        if geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {', '.join(GEOMETRIES)}, got {geometry!r}")
        if geometry == "release" and self.exact_corners:
            raise ValueError(
                "exact_corners=True is a choice of the consistent geometry; geometry='release' needs exact_corners=False"
            )
        self.geometry = geometry

    def extra_repr(self) -> str:
        return (
            f"output_size={self.output_size}, scale_range={self.scale_range}, max_translation={self.max_translation}, "
            f"photometric_prob={self.photometric_prob}, per_sample={self.photometric_per_sample}, "
            f"exact_corners={self.exact_corners}, geometry={self.geometry!r}"
        )

    def sample_params(
        self, batch_size: int, height: int, width: int, generator: Optional[torch.Generator] = None
    ) -> AugmentationParams:
        """Draw the per-sample parameters. Order: s (B,), t (B, 2) as (t_y, t_x), coin(s), gamma, brightness, colour."""
        b = batch_size
        s = _uniform(*self.scale_range, (b,), generator)
        size = torch.tensor([height, width], dtype=torch.float64)
        crop = torch.floor(size.unsqueeze(0) * s.unsqueeze(1)).clamp(min=2.0)  # (B, 2) (h_s, w_s)
        crop = torch.minimum(crop, size.unsqueeze(0))
        bound = torch.clamp(1.0 - s, max=self.max_translation).unsqueeze(1) * 0.5 * size.unsqueeze(0)
        t = _uniform(-1.0, 1.0, (b, 2), generator) * bound  # (B, 2) columns (t_y, t_x)
        start = (size.unsqueeze(0) - crop) / 2.0 + t
        start = torch.minimum(start.clamp(min=0.0), size.unsqueeze(0) - crop)  # guard (see module doc)
        out = torch.tensor(self.output_size, dtype=torch.float64).unsqueeze(0)
        resize = (out - 1.0) / (crop - 1.0) if self.exact_corners else out / crop
        image_start, image_resize = start, resize
        if self.geometry == "release":
            # intrinsics: the release's crop start, half an output pixel right of the field's
            start = start + 0.5 / resize
            # images: the release samples at (size - 1) / size of the position its intrinsics claim
            shrink = (size - 1.0) / size
            image_start, image_resize = start * shrink, resize / shrink
        n_coins = b if self.photometric_per_sample else 1
        coins = torch.rand((n_coins,), generator=generator, dtype=torch.float64) < self.photometric_prob
        photometric = coins.expand(b).clone()
        gamma = _uniform(*self.gamma_range, (b,), generator)
        brightness = _uniform(*self.brightness_range, (b,), generator)
        color = _uniform(*self.color_range, (b, 3), generator)
        return AugmentationParams(
            scale=s,
            crop_size=crop,
            offset=start.flip(1),  # (x0, y0)
            resize=resize.flip(1),  # (s_x, s_y)
            photometric=photometric,
            gamma=gamma,
            brightness=brightness,
            color=color,
            image_offset=image_start.flip(1),
            image_resize=image_resize.flip(1),
        )

    @staticmethod
    def apply_photometric(images: Tensor, params: AugmentationParams) -> Tensor:
        """gamma, brightness, colour, clip for (B, C·k, H, W) images holding k RGB images per sample."""
        b, c, h, w = images.shape
        dev, dt = images.device, images.dtype
        x = images.view(b, c // 3, 3, h, w)
        gamma = params.gamma.to(dev, dt).view(b, 1, 1, 1, 1)
        gain = (params.brightness.view(b, 1) * params.color).to(dev, dt).view(b, 1, 3, 1, 1)
        out = (x.clamp(min=0.0) ** gamma * gain).clamp(0.0, 1.0)
        apply = params.photometric.to(dev).view(b, 1, 1, 1, 1)
        return torch.where(apply, out, x).view(b, c, h, w)

    @torch.no_grad()
    def forward(self, batch: Dict[str, Tensor], generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
        b, h, w = _check_batch(batch)
        params = self.sample_params(b, h, w, generator)
        stacked = torch.cat([batch[k] for k in IMAGE_KEYS], dim=1)  # (B, 12, H, W): one resampling
        out_images = resample_crop(stacked, params.image_offset, params.image_resize, self.output_size)
        out_images = self.apply_photometric(out_images, params)
        out = dict(batch)
        for i, key in enumerate(IMAGE_KEYS):
            out[key] = out_images[:, 3 * i : 3 * i + 3].contiguous()
        for key in K_KEYS:
            K = batch[key]
            K_new = geometry.scale_intrinsics(
                geometry.crop_intrinsics(K.double(), params.offset[:, 0].to(K.device), params.offset[:, 1].to(K.device)),
                params.resize[:, 0].to(K.device).view(b, 1),
                params.resize[:, 1].to(K.device).view(b, 1),
            )
            out[key] = K_new.to(K.dtype)
        dev = batch[IMAGE_KEYS[0]].device
        out["aug_size"] = torch.tensor(self.output_size, dtype=torch.int64, device=dev).expand(b, 2).clone()
        out["aug_offset"] = params.offset.to(dev)
        out["aug_resize"] = params.resize.to(dev)
        out["aug_photometric"] = params.photometric.to(dev)
        return out


def resize_only(
    images: Sequence[Tensor],
    K: Union[Tensor, Sequence[Tensor]],
    size: Tuple[int, int] = (256, 832),
    exact_corners: bool = False,
) -> Tuple[List[Tensor], Union[Tensor, List[Tensor]]]:
    """Validation/evaluation resize: bilinear (align_corners=True) to ``size`` = (H_out, W_out).

    Images (B, 3, H, W) are resized with ``F.interpolate(align_corners=True)``, which maps
    u -> u·(W_out - 1)/(W_in - 1). By default K is scaled by plain multiplication with
    (W_out/W_in, H_out/H_in) (``geometry.scale_intrinsics``, the field's convention,
    REFERENCE.md §6.4/§13): an approximation of that map, off by u·|W_out/W_in - (W_out-1)/(W_in-1)|,
    at most |1 - W_out/W_in| px at the last column (0.33 px for 1242 -> 832; 0 at u = 0).
    ``exact_corners=True`` scales K by (W_out - 1)/(W_in - 1) instead, exactly consistent with
    the pixels. Returns (resized images, K) with K a tensor or list as given.
    """
    images = list(images)
    if not images:
        raise ValueError("resize_only needs at least one image tensor")
    h, w = images[0].shape[-2:]
    for i, img in enumerate(images):
        if img.dim() != 4 or tuple(img.shape[-2:]) != (h, w):
            raise ValueError(f"images[{i}] must be (B, C, {h}, {w}) like images[0], got {tuple(img.shape)}")
    h_out, w_out = int(size[0]), int(size[1])
    if exact_corners:
        if h < 2 or w < 2:
            raise ValueError(f"exact_corners needs images of at least 2x2, got {h}x{w}")
        sx, sy = (w_out - 1) / (w - 1), (h_out - 1) / (h - 1)
    else:
        sx, sy = w_out / w, h_out / h
    out_images = [F.interpolate(img, size=(h_out, w_out), mode="bilinear", align_corners=True) for img in images]
    if isinstance(K, Tensor):
        return out_images, geometry.scale_intrinsics(K, sx, sy)
    return out_images, [geometry.scale_intrinsics(k, sx, sy) for k in K]


class ResizeOnly(nn.Module):
    """``resize_only`` on a batch dict (keys as :class:`SceneFlowAugmentation`), adds ``aug_size``."""

    def __init__(self, output_size: Tuple[int, int] = (256, 832), exact_corners: bool = False) -> None:
        super().__init__()
        self.output_size = (int(output_size[0]), int(output_size[1]))
        self.exact_corners = bool(exact_corners)

    @torch.no_grad()
    def forward(self, batch: Dict[str, Tensor], generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
        image_keys = [k for k in IMAGE_KEYS if k in batch]
        b, _, _ = _check_batch(batch, image_keys)
        images, Ks = resize_only([batch[k] for k in image_keys], [batch[k] for k in K_KEYS], self.output_size, self.exact_corners)
        out = dict(batch)
        out.update(zip(image_keys, images))
        out.update(zip(K_KEYS, Ks))
        dev = images[0].device
        out["aug_size"] = torch.tensor(self.output_size, dtype=torch.int64, device=dev).expand(b, 2).clone()
        return out
