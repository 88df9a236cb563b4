"""Pictures of optical flow, disparity, depth and scene flow. Every function returns RGB uint8.

PNG writing goes through :func:`save_rgb_png` only (RGB -> BGR for cv2 there, atomic rename).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from .io_utils import atomic_save_png

__all__ = [
    "make_colorwheel",
    "flow_to_color",
    "disparity_to_color",
    "depth_to_color",
    "scene_flow_to_color",
    "overview_image",
    "save_rgb_png",
]

# Segment lengths of the Middlebury colour wheel (Baker et al., "A Database and Evaluation
# Methodology for Optical Flow"): red-yellow, yellow-green, green-cyan, cyan-blue, blue-magenta, magenta-red.
_WHEEL_SEGMENTS = (15, 6, 4, 11, 13, 6)


def make_colorwheel() -> np.ndarray:
    """The Middlebury wheel: (55, 3) float RGB in [0, 255], starting at red and turning through yellow, green, cyan, blue, magenta."""
    # (start colour, channel that ramps, ramp direction) for each segment.
    anchors = [
        ((255, 0, 0), 1, +1),    # red -> yellow: G up
        ((255, 255, 0), 0, -1),  # yellow -> green: R down
        ((0, 255, 0), 2, +1),    # green -> cyan: B up
        ((0, 255, 255), 1, -1),  # cyan -> blue: G down
        ((0, 0, 255), 0, +1),    # blue -> magenta: R up
        ((255, 0, 255), 2, -1),  # magenta -> red: B down
    ]
    rows = []
    for n, (start, channel, direction) in zip(_WHEEL_SEGMENTS, anchors):
        ramp = np.floor(255.0 * np.arange(n) / n)
        seg = np.tile(np.asarray(start, dtype=np.float64), (n, 1))
        seg[:, channel] = ramp if direction > 0 else 255.0 - ramp
        rows.append(seg)
    return np.concatenate(rows, axis=0)


def flow_to_color(flow: np.ndarray, max_flow: Optional[float] = None) -> np.ndarray:
    """Optical flow (H, W, 2), (u, v) in pixels, v down, to an RGB uint8 (H, W, 3) picture.

    Middlebury convention: hue = direction (right red, down yellow-orange, left cyan-blue,
    up blue-violet), saturation = magnitude / max_flow (zero flow white; beyond max_flow the
    colour is darkened to 75 %). max_flow defaults to the largest finite magnitude. Non-finite
    vectors are black.
    """
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got shape {flow.shape}")
    u, v = flow[..., 0], flow[..., 1]
    valid = np.isfinite(u) & np.isfinite(v)
    u = np.where(valid, u, 0.0)
    v = np.where(valid, v, 0.0)
    rad = np.sqrt(u * u + v * v)
    if max_flow is None:
        max_flow = float(rad.max()) if rad.size else 0.0
    if not max_flow > 0:
        max_flow = 1.0
    rad = rad / max_flow
    wheel = make_colorwheel()
    ncols = wheel.shape[0]
    angle = np.arctan2(-v, -u) / np.pi  # in [-1, 1]; flow (1, 0) -> +-1 -> red
    fk = (angle + 1.0) / 2.0 * (ncols - 1)
    k0 = np.floor(fk).astype(np.int64)
    k1 = (k0 + 1) % ncols
    frac = (fk - k0)[..., None]
    col = ((1.0 - frac) * wheel[k0] + frac * wheel[k1]) / 255.0
    inside = (rad <= 1.0)[..., None]
    col = np.where(inside, 1.0 - rad[..., None] * (1.0 - col), col * 0.75)
    col = np.where(valid[..., None], col, 0.0)
    return np.clip(np.floor(255.0 * col), 0, 255).astype(np.uint8)


def _colormap(normalised: np.ndarray, valid: np.ndarray, colormap: int) -> np.ndarray:
    gray = np.clip(np.round(255.0 * np.where(valid, normalised, 0.0)), 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(gray, colormap), cv2.COLOR_BGR2RGB)  # cv2 colour maps are BGR
    rgb[~valid] = 0
    return rgb


def _as_2d(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3 and x.shape[2] == 1:
        x = x[..., 0]
    if x.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {x.shape}")
    return x


def disparity_to_color(disp: np.ndarray, vmax: Optional[float] = None, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """Disparity (H, W) (any unit) to RGB uint8: value / vmax through MAGMA (near = bright).

    vmax defaults to the 99th percentile of the finite positive values; non-finite or
    non-positive pixels are black.
    """
    disp = _as_2d(disp, "disp")
    valid = np.isfinite(disp) & (disp > 0)
    if vmax is None:
        vmax = float(np.percentile(disp[valid], 99)) if valid.any() else 1.0
    vmax = vmax if vmax > 0 else 1.0
    return _colormap(disp / vmax, valid, colormap)


def depth_to_color(depth: np.ndarray, min_depth: Optional[float] = None, max_depth: Optional[float] = None,
                   colormap: int = cv2.COLORMAP_INFERNO) -> np.ndarray:
    """Depth (H, W) in metres to RGB uint8, coloured by inverse depth through INFERNO (near = bright).

    Inverse depth spreads the colours where depth is resolved (near); min_depth (default: the
    1st percentile) maps to the brightest colour, max_depth (default: the largest finite value)
    to the darkest. Non-finite or non-positive pixels are black.
    """
    depth = _as_2d(depth, "depth")
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape + (3,), dtype=np.uint8)
    lo = float(np.percentile(depth[valid], 1)) if min_depth is None else float(min_depth)
    hi = float(depth[valid].max()) if max_depth is None else float(max_depth)
    lo = max(lo, 1e-6)
    hi = max(hi, lo * (1 + 1e-6))
    inv = 1.0 / np.clip(np.where(valid, depth, hi), lo, hi)
    normalised = (inv - 1.0 / hi) / (1.0 / lo - 1.0 / hi)
    return _colormap(normalised, valid, colormap)


def scene_flow_to_color(sf: np.ndarray, max_motion: Optional[float] = None) -> np.ndarray:
    """Scene flow (H, W, 3) in metres to RGB uint8: (R, G, B) = 0.5 + 0.5 * (x, y, z) / max_motion.

    Zero motion is mid grey; +x (right) reddens, +y (down) greens, +z (away from the camera)
    blues, clipped at max_motion (default: the 99th percentile of the per-component absolute
    values). Camera-frame scene flow includes ego-motion, so static scenery is coloured too.
    Non-finite pixels are black.
    """
    sf = np.asarray(sf, dtype=np.float64)
    if sf.ndim != 3 or sf.shape[2] != 3:
        raise ValueError(f"sf must be (H, W, 3), got shape {sf.shape}")
    valid = np.isfinite(sf).all(axis=2)
    if max_motion is None:
        values = np.abs(sf[valid])
        max_motion = float(np.percentile(values, 99)) if values.size else 1.0
    max_motion = max_motion if max_motion > 0 else 1.0
    rgb = 0.5 + 0.5 * np.clip(np.where(valid[..., None], sf, 0.0) / max_motion, -1.0, 1.0)
    out = np.round(255.0 * rgb).astype(np.uint8)
    out[~valid] = 0
    return out


def _check_rgb(rgb: np.ndarray, name: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {rgb.dtype}")
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name} must be (H, W, 3) RGB or (H, W) gray, got shape {rgb.shape}")
    return rgb


def overview_image(panels: Sequence[Tuple[str, np.ndarray]], columns: int = 2, title_height: int = 18,
                   gap: int = 2) -> np.ndarray:
    """Grid of titled RGB panels (all resized to the first panel's size); RGB uint8.

    Args:
        panels: (title, rgb) pairs, rgb (H, W, 3) or (H, W) uint8.
        columns: panels per row.
        title_height: pixels of the black title strip above each panel.
        gap: black pixels between cells.
    """
    if not panels:
        raise ValueError("overview_image needs at least one panel")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    images = [_check_rgb(img, f"panel {i} ({title!r})") for i, (title, img) in enumerate(panels)]
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    cell_h, cell_w = title_height + h, w
    canvas = np.zeros((rows * cell_h + (rows - 1) * gap, columns * cell_w + (columns - 1) * gap, 3), dtype=np.uint8)
    scale = max(0.3, min(0.5, title_height / 36.0))
    for i, ((title, _), img) in enumerate(zip(panels, images)):
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        r, c = divmod(i, columns)
        y0, x0 = r * (cell_h + gap), c * (cell_w + gap)
        canvas[y0 + title_height:y0 + cell_h, x0:x0 + w] = img
        strip = np.ascontiguousarray(canvas[y0:y0 + title_height, x0:x0 + w])
        cv2.putText(strip, str(title), (3, title_height - 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
        canvas[y0:y0 + title_height, x0:x0 + w] = strip
    return canvas


def save_rgb_png(path: Union[str, os.PathLike], rgb: np.ndarray) -> Path:
    """Write an RGB (or gray) uint8 image as PNG: RGB -> BGR for cv2, temp file + os.replace. Returns the path."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)):
        raise ValueError(f"save_rgb_png expects a uint8 (H, W, 3) RGB or (H, W) image, got {rgb.dtype} {rgb.shape}")
    image = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    return atomic_save_png(path, image)
