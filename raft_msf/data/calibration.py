"""KITTI ``calib_cam_to_cam.txt`` reading and writing, and the KITTI intrinsics tables.

File format (KITTI raw per-date calibration, and the KITTI Scene Flow 2015
``calib_cam_to_cam/XXXXXX.txt`` files, REFERENCE.md §6.3): one ``key: values`` entry per line,
values separated by spaces. Keys: ``calib_time`` (a date string), ``corner_dist`` and, for
cameras x = 00..03, ``S_x`` (2: width height), ``K_x`` (9, row-major 3x3), ``D_x`` (5),
``R_x`` (9), ``T_x`` (3), ``S_rect_x`` (2), ``R_rect_x`` (9) and ``P_rect_x`` (12, row-major
3x4). Cameras 02 / 03 are the left / right colour cameras; K = P_rect_0x[:3, :3].

:func:`read_calib_cam_to_cam` returns *flat* float64 arrays exactly as stored (reshape with
the helpers), or strings for non-numeric entries such as ``calib_time``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, Mapping, Sequence, Tuple, Union

import numpy as np

from ..io_utils import PathLike, atomic_write_text

__all__ = [
    "KITTI_RAW_INTRINSICS_BY_DATE",
    "KITTI_RAW_IMAGE_SIZE_BY_DATE",
    "KITTI_2015_DATE_BY_WIDTH",
    "KITTI_2015_INTRINSICS_BY_WIDTH",
    "CalibValue",
    "read_calib_cam_to_cam",
    "format_calib_cam_to_cam",
    "write_calib_cam_to_cam",
    "intrinsics_from_calib",
    "projection_from_calib",
    "baseline_from_calib",
    "image_size_from_calib",
    "kitti2015_intrinsics_for_width",
]

CalibValue = Union[np.ndarray, str]

# Number of values of the standard keys (prefix match on ``<name>_<camera>``).
_KEY_SIZES = {"S": 2, "K": 9, "D": 5, "R": 9, "T": 3, "S_rect": 2, "R_rect": 9, "P_rect": 12}
_KEY_RE = re.compile(r"^(S|K|D|R|T|S_rect|R_rect|P_rect)_\d\d$")


def _kitti_K(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


#: Rectified left-colour intrinsics K = P_rect_02[:3, :3] of the five KITTI raw dates.
KITTI_RAW_INTRINSICS_BY_DATE: Dict[str, np.ndarray] = {
    "2011_09_26": _kitti_K(721.5377, 609.5593, 172.8540),
    "2011_09_28": _kitti_K(707.0493, 604.0814, 180.5066),
    "2011_09_29": _kitti_K(718.3351, 600.3891, 181.5122),
    "2011_09_30": _kitti_K(707.0912, 601.8873, 183.1104),
    "2011_10_03": _kitti_K(718.8560, 607.1928, 185.2157),
}
#: Rectified image size (width, height) = S_rect_02 of each date.
KITTI_RAW_IMAGE_SIZE_BY_DATE: Dict[str, Tuple[int, int]] = {
    "2011_09_26": (1242, 375),
    "2011_09_28": (1224, 370),
    "2011_09_29": (1238, 374),
    "2011_09_30": (1226, 370),
    "2011_10_03": (1241, 376),
}
#: KITTI Scene Flow 2015 frames: image width -> recording date (Self-Mono-SF's rule).
KITTI_2015_DATE_BY_WIDTH: Dict[int, str] = {1242: "2011_09_26", 1224: "2011_09_28", 1238: "2011_09_29",
                                            1226: "2011_09_30", 1241: "2011_10_03"}
#: KITTI Scene Flow 2015 frames: image width -> K (3x3) of that date.
KITTI_2015_INTRINSICS_BY_WIDTH: Dict[int, np.ndarray] = {
    width: KITTI_RAW_INTRINSICS_BY_DATE[date] for width, date in KITTI_2015_DATE_BY_WIDTH.items()
}


def kitti2015_intrinsics_for_width(width: int) -> np.ndarray:
    """K (3x3 float64 copy) of a KITTI 2015 frame of the given (original) image width."""
    try:
        return KITTI_2015_INTRINSICS_BY_WIDTH[int(width)].copy()
    except KeyError:
        known = ", ".join(f"{w} ({d})" for w, d in sorted(KITTI_2015_DATE_BY_WIDTH.items()))
        raise ValueError(
            f"no KITTI 2015 intrinsics for image width {width}: expected one of the KITTI widths {known}; "
            "for resized or non-KITTI images read the calib_cam_to_cam file instead"
        ) from None


# --------------------------------------------------------------------------- reading


def read_calib_cam_to_cam(path: PathLike) -> Dict[str, CalibValue]:
    """Parse a KITTI ``calib_cam_to_cam.txt`` into ``{key: flat float64 array or str}``.

    Each non-empty line is split at its first ':'; values that all parse as floats become an
    array, values that are not numbers at all (``calib_time``) stay a string. A line without
    ':', an empty key, a duplicated key, a partly numeric value, or a standard key with the
    wrong number of values raises ValueError naming the file and the line.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"calibration file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: expected a text calib_cam_to_cam file, could not decode it as UTF-8 ({exc})") from None
    calib: Dict[str, CalibValue] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        where = f"{p}, line {number}"
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{where}: expected 'key: values', got {raw!r}")
        if key in calib:
            raise ValueError(f"{where}: key {key!r} appears twice")
        tokens = value.split()
        numbers = []
        for token in tokens:
            try:
                numbers.append(float(token))
            except ValueError:
                numbers.append(None)
        if tokens and all(n is None for n in numbers):
            calib[key] = value.strip()
            continue
        if any(n is None for n in numbers):
            bad = [t for t, n in zip(tokens, numbers) if n is None]
            raise ValueError(f"{where}: expected numbers for {key!r}, got non-numeric values {bad} in {raw!r}")
        array = np.asarray(numbers, dtype=np.float64)
        match = _KEY_RE.match(key)
        if match and array.size != _KEY_SIZES[match.group(1)]:
            raise ValueError(
                f"{where}: expected {_KEY_SIZES[match.group(1)]} values for {key!r}, got {array.size}"
            )
        calib[key] = array
    if not calib:
        raise ValueError(f"{p}: expected KITTI calibration entries ('key: values' lines), the file is empty")
    return calib


def _numeric(calib: Mapping[str, CalibValue], key: str, size: int) -> np.ndarray:
    if key not in calib:
        raise KeyError(f"calibration has no {key!r} entry (keys: {', '.join(sorted(calib))})")
    value = calib[key]
    if isinstance(value, str) or np.asarray(value).size != size:
        raise ValueError(f"calibration entry {key!r} must hold {size} numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64).reshape(-1)


def projection_from_calib(calib: Mapping[str, CalibValue], camera: int = 2) -> np.ndarray:
    """Rectified projection matrix P_rect_0<camera> (3x4 float64)."""
    return _numeric(calib, f"P_rect_{camera:02d}", 12).reshape(3, 4).copy()


def intrinsics_from_calib(calib: Mapping[str, CalibValue], camera: int = 2) -> np.ndarray:
    """K = P_rect_0<camera>[:3, :3] (3x3 float64)."""
    return projection_from_calib(calib, camera)[:, :3].copy()


def baseline_from_calib(calib: Mapping[str, CalibValue], left: int = 2, right: int = 3) -> float:
    """Stereo baseline in metres from the rectified projections: P[0,3] = -f * t_x of each camera.

    Equals (P02[0,3] - P03[0,3]) / f when both cameras share f (always true for KITTI's
    rectified cameras); each P is divided by its own f otherwise. KITTI 2011_09_26 gives
    ~0.533 m; the package uses :data:`raft_msf.geometry.KITTI_BASELINE_M` (0.54) for training
    and evaluation, like the reference code.
    """
    p_left = projection_from_calib(calib, left)
    p_right = projection_from_calib(calib, right)
    return float(p_left[0, 3] / p_left[0, 0] - p_right[0, 3] / p_right[0, 0])


def image_size_from_calib(calib: Mapping[str, CalibValue], camera: int = 2) -> Tuple[int, int]:
    """Rectified image size (width, height) = S_rect_0<camera>."""
    size = _numeric(calib, f"S_rect_{camera:02d}", 2)
    return int(round(size[0])), int(round(size[1]))


# --------------------------------------------------------------------------- writing


def _fmt(values: Union[np.ndarray, Sequence[float]]) -> str:
    # repr(float) is the shortest string that parses back to the same float64: exact round trip.
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 intrinsics matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name} must be finite with positive focal lengths, got {K.tolist()}")
    return K


def format_calib_cam_to_cam(
    K_left: np.ndarray,
    K_right: np.ndarray,
    baseline_m: float,
    image_size_wh: Tuple[int, int],
    calib_time: str = "09-Jan-2012 13:57:47",
) -> str:
    """Text of a calib_cam_to_cam file for an ideal rectified stereo rig (see :func:`write_calib_cam_to_cam`)."""
    K_left = _check_K(K_left, "K_left")
    K_right = _check_K(K_right, "K_right")
    if not np.isfinite(baseline_m) or baseline_m <= 0:
        raise ValueError(f"baseline_m must be a positive number of metres, got {baseline_m}")
    width, height = (int(image_size_wh[0]), int(image_size_wh[1]))
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size_wh must be positive (width, height), got {image_size_wh}")
    # Cameras 00/01 (grayscale pair) are written identical to 02/03: an ideal rig where the
    # reference camera is the left colour camera, so P_rect_02 has no translation.
    lines = [f"calib_time: {calib_time}", f"corner_dist: {_fmt([0.0995])}"]
    eye = np.eye(3)
    for cam in range(4):
        K = K_left if cam % 2 == 0 else K_right
        t_x = 0.0 if cam % 2 == 0 else -float(baseline_m)
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = K[0, 0] * t_x
        c = f"{cam:02d}"
        lines += [
            f"S_{c}: {_fmt([width, height])}",
            f"K_{c}: {_fmt(K)}",
            f"D_{c}: {_fmt(np.zeros(5))}",
            f"R_{c}: {_fmt(eye)}",
            f"T_{c}: {_fmt([t_x, 0.0, 0.0])}",
            f"S_rect_{c}: {_fmt([width, height])}",
            f"R_rect_{c}: {_fmt(eye)}",
            f"P_rect_{c}: {_fmt(P)}",
        ]
    return "\n".join(lines) + "\n"


def write_calib_cam_to_cam(
    path: PathLike,
    K_left: np.ndarray,
    K_right: np.ndarray,
    baseline_m: float,
    image_size_wh: Tuple[int, int],
    calib_time: str = "09-Jan-2012 13:57:47",
) -> Path:
    """Write a KITTI calib_cam_to_cam file for an ideal rectified stereo rig, atomically.

    All standard keys are written (calib_time, corner_dist and S/K/D/R/T/S_rect/R_rect/P_rect
    for cameras 00..03). Cameras 00/02 use ``K_left`` with P = [K | 0]; cameras 01/03 use
    ``K_right`` with P = [K | (-f*b, 0, 0)] and T = (-b, 0, 0); distortion is zero, rotations
    and rectifying rotations the identity, S = S_rect = ``image_size_wh`` (width, height).
    Floats are written with Python's shortest round-trip repr, so reading gives back the
    exact values and :func:`baseline_from_calib` gives back ``baseline_m`` (to float rounding).
    """
    return atomic_write_text(path, format_calib_cam_to_cam(K_left, K_right, baseline_m, image_size_wh, calib_time))
