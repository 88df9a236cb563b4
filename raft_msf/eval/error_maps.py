"""KITTI-style error-map pictures (the devkit's log-colour disparity / flow / scene-flow error maps).

The KITTI devkit (io_disp.h / io_flow.h ``errorImage``, evaluate_scene_flow.cpp) colours every GT-valid
pixel by the normalised error ``n = min(e / 3, 20 · e / |gt|)`` -- 1.0 is exactly the outlier
boundary (3 px or 5 %) -- using a 10-entry log colour table (blue = small, red = large), halves
the colour where the pixel is occluded (valid in the occ map, not in the noc map), and paints each
pixel as a 3×3 block (later pixels in raster order overwrite earlier ones; the outermost one-pixel
border is not a centre). Pixels without GT stay black. For scene flow, ``n`` is the maximum of the
D1, D2 and Fl normalised errors over the pixels where all three are valid.

This module re-implements that behaviour vectorised in numpy from the documented table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

import numpy as np

from .metrics import OUTLIER_ABS_PX, OUTLIER_REL

__all__ = [
    "LOG_COLOR_TABLE",
    "normalized_error",
    "log_color",
    "disparity_error_image",
    "flow_error_image",
    "scene_flow_error_image",
    "save_error_image",
]

#: (lower, upper, R, G, B) of the devkit's log colour map; n in [lower, upper) gets (R, G, B).
LOG_COLOR_TABLE = np.array(
    [
        [0.0, 0.0625, 49, 54, 149],
        [0.0625, 0.125, 69, 117, 180],
        [0.125, 0.25, 116, 173, 209],
        [0.25, 0.5, 171, 217, 233],
        [0.5, 1.0, 224, 243, 248],
        [1.0, 2.0, 254, 224, 144],
        [2.0, 4.0, 253, 174, 97],
        [4.0, 8.0, 244, 109, 67],
        [8.0, 16.0, 215, 48, 39],
        [16.0, 1e9, 165, 0, 38],
    ],
    dtype=np.float64,
)

# 20 = 1 / 0.05: the relative part of the normalised error reaches 1 at the 5 % boundary.
_REL_SCALE = 1.0 / OUTLIER_REL


def normalized_error(err: np.ndarray, gt_mag: np.ndarray) -> np.ndarray:
    """``min(err / 3, 20 · err / |gt|)``: 1.0 at the outlier boundary, > 1 for outliers."""
    err = np.asarray(err, np.float64)
    mag = np.abs(np.asarray(gt_mag, np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(mag > 0, _REL_SCALE * err / np.where(mag > 0, mag, 1.0), np.inf)
    n = np.minimum(err / OUTLIER_ABS_PX, rel)
    return np.where(np.isfinite(n), n, LOG_COLOR_TABLE[-1, 0])  # NaN/inf errors -> the top colour


def log_color(n_err: np.ndarray) -> np.ndarray:
    """(…, 3) uint8 colour of the normalised error through :data:`LOG_COLOR_TABLE`."""
    n = np.asarray(n_err, np.float64)
    idx = np.searchsorted(LOG_COLOR_TABLE[:, 1], n, side="right")  # first bin whose upper > n
    idx = np.clip(idx, 0, len(LOG_COLOR_TABLE) - 1)
    return LOG_COLOR_TABLE[idx, 2:5].astype(np.uint8)


def _paint(n_err: np.ndarray, valid: np.ndarray, noc_valid: Optional[np.ndarray]) -> np.ndarray:
    """Devkit painting: colour, halve occluded pixels, 3×3 blocks in raster order (last write wins)."""
    h, w = valid.shape
    if n_err.shape != valid.shape or (noc_valid is not None and noc_valid.shape != valid.shape):
        got = {"error": n_err.shape, "valid": valid.shape, "noc_valid": None if noc_valid is None else noc_valid.shape}
        raise ValueError(f"error-map inputs must share one (H, W) shape, got {got}")
    colors = log_color(n_err).astype(np.float64)
    if noc_valid is not None:
        occluded = valid & ~noc_valid
        colors[occluded] *= 0.5
    colors = colors.astype(np.uint8)  # the devkit truncates (uint8_t)(c * 0.5)
    centre = valid.copy()
    centre[0, :] = centre[-1, :] = False  # the devkit loops v = 1..H-2, u = 1..W-2
    centre[:, 0] = centre[:, -1] = False
    out = np.zeros((h, w, 3), np.uint8)
    if h < 3 or w < 3:
        return out
    # Target pixel (y, x) is written by centres (y - dy, x - dx) for dy, dx in {-1, 0, 1}; in raster
    # order the centre with the larger row, then the larger column, writes last. Iterating centre
    # offsets (cy, cx) = (y + oy, x + ox) from (-1, -1) up to (1, 1) and overwriting reproduces that.
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            ys = slice(max(0, -oy), h - max(0, oy))  # target rows whose centre row y + oy is inside
            xs = slice(max(0, -ox), w - max(0, ox))
            cs_y = slice(max(0, oy), h - max(0, -oy))
            cs_x = slice(max(0, ox), w - max(0, -ox))
            sel = centre[cs_y, cs_x]
            tgt = out[ys, xs]
            tgt[sel] = colors[cs_y, cs_x][sel]
    return out


def _as_map(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got {a.shape}")
    return a


def _as_flow(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, np.float64)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[-1] != 2 and a.shape[0] == 2:
        a = np.moveaxis(a, 0, -1)
    if a.ndim != 3 or a.shape[-1] != 2:
        raise ValueError(f"{name} must be (H, W, 2), got {a.shape}")
    return a


def disparity_error_image(pred, gt, valid, noc_valid=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB log-colour disparity error map (devkit ``DisparityImage::errorImage``)."""
    pred = _as_map(pred, "pred").astype(np.float64)
    gt = _as_map(gt, "gt").astype(np.float64)
    valid = _as_map(valid, "valid").astype(bool)
    noc = None if noc_valid is None else _as_map(noc_valid, "noc_valid").astype(bool)
    return _paint(normalized_error(np.abs(pred - gt), gt), valid, noc)


def flow_error_image(pred, gt, valid, noc_valid=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB log-colour optical-flow error map (devkit ``FlowImage::errorImage``)."""
    pred = _as_flow(pred, "pred")
    gt = _as_flow(gt, "gt")
    valid = _as_map(valid, "valid").astype(bool)
    noc = None if noc_valid is None else _as_map(noc_valid, "noc_valid").astype(bool)
    err = np.sqrt(((pred - gt) ** 2).sum(-1))
    return _paint(normalized_error(err, np.sqrt((gt**2).sum(-1))), valid, noc)


def scene_flow_error_image(
    pred_disp1, pred_disp2, pred_flow, gt_disp1, valid1, gt_disp2, valid2, gt_flow, valid_flow, noc_valid=None
) -> np.ndarray:
    """(H, W, 3) uint8 RGB scene-flow error map: max of the D1, D2, Fl normalised errors.

    Coloured where all three GT maps are valid; ``noc_valid`` (e.g. the flow_noc mask, as the devkit
    uses) halves occluded pixels.
    """
    d1p, d1g = _as_map(pred_disp1, "pred_disp1").astype(np.float64), _as_map(gt_disp1, "gt_disp1").astype(np.float64)
    d2p, d2g = _as_map(pred_disp2, "pred_disp2").astype(np.float64), _as_map(gt_disp2, "gt_disp2").astype(np.float64)
    fp, fg = _as_flow(pred_flow, "pred_flow"), _as_flow(gt_flow, "gt_flow")
    valid = _as_map(valid1, "valid1").astype(bool) & _as_map(valid2, "valid2").astype(bool)
    valid &= _as_map(valid_flow, "valid_flow").astype(bool)
    n = np.maximum(normalized_error(np.abs(d1p - d1g), d1g), normalized_error(np.abs(d2p - d2g), d2g))
    n = np.maximum(n, normalized_error(np.sqrt(((fp - fg) ** 2).sum(-1)), np.sqrt((fg**2).sum(-1))))
    noc = None if noc_valid is None else _as_map(noc_valid, "noc_valid").astype(bool)
    return _paint(n, valid, noc)


def save_error_image(path: Union[str, Path], rgb: np.ndarray) -> None:
    """Write an RGB uint8 picture atomically (via raft_msf.viz / io_utils when available)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    try:
        from ..viz import save_rgb_png
    except ImportError:
        save_rgb_png = None
    if save_rgb_png is not None:
        save_rgb_png(path, rgb)
        return
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(path)
