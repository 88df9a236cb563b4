"""KITTI PNG codecs (disparity and optical flow) and the RGB image reader.

Encodings (KITTI Scene Flow 2015 devkit, REFERENCE.md §6.5):

* Disparity: single-channel uint16, ``d = v / 256`` pixels, ``v == 0`` means invalid.
* Optical flow: 3-channel uint16 with R = u, G = v, B = valid; ``u = (R - 2**15) / 64``,
  ``v = (G - 2**15) / 64``, invalid where B == 0 (flow reported as 0 there). cv2 stores
  channels as BGR, so the readers and writers reverse the channel order.

Writer decisions (the devkit reads any uint16, so these only affect quantisation):

* Rounding: ``rounding="nearest"`` (default) rounds ``d * 256`` and ``64 * u + 2**15`` to the
  nearest integer (ties to even), so the quantisation error is at most 1/512 px for disparity
  and 1/128 px for flow, and unbiased. ``rounding="truncate"`` reproduces the devkit's C++
  ``(uint16_t)`` cast (floor for the non-negative values written).
* Range: codes are clipped to [0, 65535] (disparity in [0, 255.996] px, flow in
  [-512, 511.98] px).
* Invalid pixels are written as 0 (disparity) or (0, 0, 0) (flow). Non-finite values are
  invalid.
* A *valid* disparity whose code would be 0 (d < 1/512 with rounding, d < 1/256 with
  truncation, or d <= 0) is clamped to code 1 (1/256 px) so it stays valid — the devkit does
  the same (``max(d * 256, 1)``). Pass ``valid`` explicitly to mark zero disparities invalid;
  with ``valid=None`` the mask is ``disp > 0`` and finite.

Values on the codec grid (multiples of 1/256 resp. 1/64 inside the range) round-trip exactly
with either rounding mode. Reading errors name the file, what was expected and what came.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..io_utils import PathLike, atomic_save_image, atomic_save_png

__all__ = [
    "DISP_SCALE",
    "FLOW_SCALE",
    "FLOW_OFFSET",
    "read_disparity_png",
    "write_disparity_png",
    "read_flow_png",
    "write_flow_png",
    "read_image",
    "write_image",
    "encode_disparity",
    "decode_disparity",
    "encode_flow",
    "decode_flow",
]

#: Disparity code = d * DISP_SCALE.
DISP_SCALE = 256.0
#: Flow code = u * FLOW_SCALE + FLOW_OFFSET.
FLOW_SCALE = 64.0
FLOW_OFFSET = 32768.0
_UINT16_MAX = 65535.0


def _imread_unchanged(path: PathLike, what: str) -> np.ndarray:
    import cv2

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} file not found: {p}")
    if not p.is_file():
        raise ValueError(f"{what} path is not a regular file: {p}")
    # cv2.imread cannot read non-ASCII paths on some platforms; decode from bytes instead.
    data = np.fromfile(str(p), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise ValueError(f"could not decode {what} file {p} ({data.size} bytes): not a readable image")
    return image


def _describe(image: np.ndarray) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    return f"{channels}-channel {image.dtype} image of size {image.shape[1]}x{image.shape[0]}"


def _round(values: np.ndarray, rounding: str) -> np.ndarray:
    if rounding == "nearest":
        return np.rint(values)
    if rounding == "truncate":
        return np.trunc(values)
    raise ValueError(f"rounding must be 'nearest' or 'truncate', got {rounding!r}")


# --------------------------------------------------------------------------- disparity


def decode_disparity(codes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(disp float32 px, valid bool) from a uint16 KITTI disparity code array."""
    codes = np.asarray(codes)
    valid = codes > 0
    return (codes.astype(np.float32) / np.float32(DISP_SCALE)), valid


def encode_disparity(disp: np.ndarray, valid: Optional[np.ndarray] = None, rounding: str = "nearest") -> np.ndarray:
    """uint16 KITTI disparity codes of ``disp`` (px); see the module docstring for the rules."""
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be an HxW array, got shape {disp.shape}")
    finite = np.isfinite(disp)
    if valid is None:
        mask = finite & (disp > 0)
    else:
        valid = np.asarray(valid)
        if valid.shape != disp.shape:
            raise ValueError(f"valid mask must have the disparity's shape {disp.shape}, got {valid.shape}")
        mask = valid.astype(bool) & finite
    codes = _round(np.where(mask, disp, 0.0) * DISP_SCALE, rounding)
    codes = np.clip(codes, 1.0, _UINT16_MAX)  # valid pixels never encode to 0 (= invalid)
    return np.where(mask, codes, 0.0).astype(np.uint16)


def read_disparity_png(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a KITTI disparity PNG: (disp float32 HxW in pixels, valid bool HxW); invalid pixels are 0."""
    image = _imread_unchanged(path, "KITTI disparity PNG")
    if image.ndim != 2 or image.dtype != np.uint16:
        raise ValueError(
            f"{path}: expected a KITTI disparity PNG (1-channel uint16, d = value/256), got a {_describe(image)}"
        )
    return decode_disparity(image)


def write_disparity_png(
    path: PathLike, disp: np.ndarray, valid: Optional[np.ndarray] = None, rounding: str = "nearest"
) -> Path:
    """Write ``disp`` (HxW, pixels) as a KITTI disparity PNG, atomically; returns the path."""
    return atomic_save_png(path, encode_disparity(disp, valid, rounding))


# --------------------------------------------------------------------------- optical flow


def decode_flow(codes_rgb: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(flow float32 HxWx2, valid bool HxW) from HxWx3 uint16 codes in **RGB** order."""
    codes_rgb = np.asarray(codes_rgb)
    valid = codes_rgb[..., 2] > 0
    flow = (codes_rgb[..., :2].astype(np.float32) - np.float32(FLOW_OFFSET)) / np.float32(FLOW_SCALE)
    flow[~valid] = 0.0
    return flow, valid


def encode_flow(flow: np.ndarray, valid: Optional[np.ndarray] = None, rounding: str = "nearest") -> np.ndarray:
    """HxWx3 uint16 KITTI flow codes in **RGB** order (R = u, G = v, B = valid)."""
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be an HxWx2 array (u, v), got shape {flow.shape}")
    finite = np.isfinite(flow).all(axis=2)
    if valid is None:
        mask = finite
    else:
        valid = np.asarray(valid)
        if valid.shape != flow.shape[:2]:
            raise ValueError(f"valid mask must have shape {flow.shape[:2]}, got {valid.shape}")
        mask = valid.astype(bool) & finite
    codes = _round(np.where(mask[..., None], flow, 0.0) * FLOW_SCALE + FLOW_OFFSET, rounding)
    codes = np.clip(codes, 0.0, _UINT16_MAX)
    out = np.zeros(flow.shape[:2] + (3,), dtype=np.uint16)
    out[..., :2] = np.where(mask[..., None], codes, 0.0).astype(np.uint16)
    out[..., 2] = mask.astype(np.uint16)
    return out


def read_flow_png(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a KITTI flow PNG: (flow float32 HxWx2 (u, v) in pixels, valid bool HxW); flow is 0 where invalid."""
    image = _imread_unchanged(path, "KITTI flow PNG")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint16:
        raise ValueError(
            f"{path}: expected a KITTI flow PNG (3-channel uint16: R = 64*u + 2^15, G = 64*v + 2^15, B = valid), "
            f"got a {_describe(image)}"
        )
    return decode_flow(image[..., ::-1])


def write_flow_png(path: PathLike, flow: np.ndarray, valid: Optional[np.ndarray] = None, rounding: str = "nearest") -> Path:
    """Write ``flow`` (HxWx2, pixels) as a KITTI flow PNG, atomically; ``valid=None`` = all finite pixels."""
    return atomic_save_png(path, np.ascontiguousarray(encode_flow(flow, valid, rounding)[..., ::-1]))


# --------------------------------------------------------------------------- images


def read_image(path: PathLike) -> np.ndarray:
    """Read an 8-bit colour image (PNG, JPEG, ...) as uint8 HxWx3 **RGB**.

    An alpha channel is dropped. Grayscale, 16-bit or otherwise unusual files raise a
    ValueError that says what was expected (8-bit, 3-channel colour) and what came; a
    missing file raises FileNotFoundError.
    """
    import cv2

    image = _imread_unchanged(path, "image")
    expected = "an 8-bit 3-channel colour image (RGB/BGR, optionally with alpha)"
    if image.dtype != np.uint8:
        raise ValueError(f"{path}: expected {expected}, got a {_describe(image)} (convert it to 8 bits per channel)")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        raise ValueError(f"{path}: expected {expected}, got a grayscale {_describe(image)}")
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"{path}: expected {expected}, got a {_describe(image)}")
    code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(image, code)


def write_image(path: PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> Path:
    """Write a uint8 HxWx3 **RGB** image atomically, as PNG or JPEG by the path's extension."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_image expects a uint8 HxWx3 RGB array, got dtype {rgb.dtype} and shape {rgb.shape}")
    return atomic_save_image(path, np.ascontiguousarray(rgb[..., ::-1]), jpeg_quality=jpeg_quality)
