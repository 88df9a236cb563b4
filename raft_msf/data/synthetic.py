"""Procedural KITTI-format driving world with exact ground truth.

A rectified stereo rig (baseline 0.54 m, KITTI 2011_09_26 intrinsics scaled to the image size)
drives forward along a straight street (per-frame ego translation, gently weaving yaw). The
world is made of axis-aligned planes — a textured ground plane (road and pavements), building
facades on both sides and a far wall at 55–75 m, so that every pixel has a finite depth and
GT — and axis-aligned boxes: static obstacles near the facades and ``num_cars`` independently
moving cars (each with its own per-frame translation). Images are rendered by vectorised
numpy ray casting (ray–plane and ray–box slab intersections, nearest hit).

Appearance (see DESIGN.md, "Synthetic world: a measured pitfall"): every surface carries a
*solid* texture fixed in world coordinates (boxes: in the box's own frame, so it moves with
the box) — a sum of sinusoids with spatial frequencies at most ``max_texture_freq`` (3.2
rad/m), on a piecewise-constant albedo (facade segments, road / pavement) — times a
view-independent Lambertian shading per face orientation. Colours are supersampled
``supersample`` x ``supersample`` (3x3) per pixel and averaged (box filter); all geometric GT
is taken at pixel centres (integers, x first, as in :mod:`raft_msf.geometry`). Optional
per-image exposure gain and Gaussian noise (off by default).

Conventions: camera x right, y down, z forward; world = camera frame of frame 0 of the scene,
ground at y = +camera height. The right camera sits at +baseline along the left camera's x
axis, so the right-image pixel of a left pixel (u, v) with disparity d is (u - d, v).
Scene flow follows KITTI / RAFT-MSF: for a frame-t pixel with 3-D point P (camera frame of t),
``P + sf`` is the same physical point at t+1 in the camera frame of t+1, so static points get
sf = -(ego-motion) and

* optical flow   = pi(K (P + sf)) - p      (``flow_occ``),
* disparity at t = f_x b / Z               (``disp_occ_0``),
* D2 disparity   = f_x b / (Z + sf_z)      (``disp_occ_1``, at frame-t pixels).

:func:`make_synthetic` writes a KITTI raw tree and a KITTI Scene Flow 2015 training tree (see
its docstring). The raw drives and the 2015 pairs are rendered from disjoint random streams
(``SeedSequence([seed, 0, i])`` vs ``[seed, 1, i]``), so they are different scenes: training on
the raw drives never sees an evaluation scene.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..geometry import KITTI_BASELINE_M
from ..io_utils import PathLike, atomic_path, atomic_save_png, atomic_write_text
from .calibration import KITTI_RAW_IMAGE_SIZE_BY_DATE, KITTI_RAW_INTRINSICS_BY_DATE, write_calib_cam_to_cam
from .kitti_png import write_disparity_png, write_flow_png, write_image

__all__ = [
    "SyntheticConfig",
    "SyntheticScene",
    "synthetic_intrinsics",
    "make_scene",
    "render_frame",
    "render_gt",
    "render_pair",
    "make_synthetic",
]

_CAMERA_HEIGHT_M = 1.65
_LANE_OFFSET_M = 3.4
_MIN_WALL_OFFSET_M = 7.5
_MAX_WALL_OFFSET_M = 11.0
_SAMPLES_PER_CHUNK = 1 << 16
# Rays whose nearest hit lies closer than (1 - _VISIBILITY_TOL) * distance-to-point are occluded.
_VISIBILITY_TOL = 1e-6
# Light direction (towards the light; y is down so the light is above) for the Lambert shading.
_LIGHT = np.array([0.35, -1.0, -0.45]) / np.linalg.norm([0.35, -1.0, -0.45])
_AMBIENT, _DIFFUSE = 0.55, 0.45


# --------------------------------------------------------------------------- configuration


@dataclass
class SyntheticConfig:
    """Parameters of :func:`make_synthetic` (each maps 1:1 to a ``raft-msf make-synthetic`` option).

    Speeds are per frame (KITTI records at 10 Hz: 1 m/frame = 36 km/h).
    """

    height: int = 128
    width: int = 416
    num_sequences: int = 2
    frames_per_sequence: int = 6
    num_kitti2015_pairs: int = 8
    num_cars: int = 4
    num_static_boxes: int = 4
    seed: int = 0
    supersample: int = 3
    noise_std: float = 0.0
    exposure_jitter: float = 0.0
    min_ego_speed: float = 0.6
    max_ego_speed: float = 1.4
    max_yaw_deg: float = 1.0
    max_car_speed: float = 1.5
    max_texture_freq: float = 3.2
    far_wall_depth: float = 70.0
    baseline_m: float = KITTI_BASELINE_M
    raw_date: str = "2011_09_26"
    raw_image_format: str = "png"
    write_gt_npy: bool = True

    def __post_init__(self) -> None:
        def need(cond: bool, message: str) -> None:
            if not cond:
                raise ValueError(f"SyntheticConfig: {message}")

        need(self.height >= 8 and self.width >= 8, f"height and width must be >= 8, got {self.height}x{self.width}")
        need(self.num_sequences >= 0 and self.num_kitti2015_pairs >= 0,
             f"num_sequences and num_kitti2015_pairs must be >= 0, got {self.num_sequences}, {self.num_kitti2015_pairs}")
        need(self.frames_per_sequence >= 2, f"frames_per_sequence must be >= 2 (a pair), got {self.frames_per_sequence}")
        need(self.num_kitti2015_pairs <= 1_000_000, f"num_kitti2015_pairs must fit 6 digits, got {self.num_kitti2015_pairs}")
        need(self.num_sequences <= 9999, f"num_sequences must fit the 4-digit drive number, got {self.num_sequences}")
        need(0 <= self.num_cars <= 254, f"num_cars must be in [0, 254] (uint8 obj_map ids), got {self.num_cars}")
        need(self.num_static_boxes >= 0, f"num_static_boxes must be >= 0, got {self.num_static_boxes}")
        need(1 <= self.supersample <= 8, f"supersample must be in [1, 8], got {self.supersample}")
        need(self.noise_std >= 0 and 0 <= self.exposure_jitter < 1,
             f"noise_std must be >= 0 and exposure_jitter in [0, 1), got {self.noise_std}, {self.exposure_jitter}")
        need(0 < self.min_ego_speed <= self.max_ego_speed <= 3.0,
             f"need 0 < min_ego_speed <= max_ego_speed <= 3 m/frame, got {self.min_ego_speed}, {self.max_ego_speed}")
        need(0 <= self.max_yaw_deg <= 3.0, f"max_yaw_deg must be in [0, 3], got {self.max_yaw_deg}")
        need(0 <= self.max_car_speed <= 3.0, f"max_car_speed must be in [0, 3] m/frame, got {self.max_car_speed}")
        need(0 < self.max_texture_freq <= 20, f"max_texture_freq must be in (0, 20] rad/m, got {self.max_texture_freq}")
        need(30 <= self.far_wall_depth <= 75,
             f"far_wall_depth must be in [30, 75] m (depths must stay <= 80 m), got {self.far_wall_depth}")
        travel = self.max_ego_speed * self.frames_per_sequence
        need(self.far_wall_depth - travel >= 20,
             f"the camera would come within 20 m of the far wall: far_wall_depth ({self.far_wall_depth}) - "
             f"max_ego_speed * frames_per_sequence ({travel:g}) must be >= 20; lower the speed or the frame count")
        need(self.baseline_m > 0, f"baseline_m must be > 0, got {self.baseline_m}")
        need(len(self.raw_date) == 10 and self.raw_date[4] == "_" and self.raw_date[7] == "_",
             f"raw_date must look like 2011_09_26 (the split format takes the first 10 characters), got {self.raw_date!r}")
        need(self.raw_image_format in ("png", "jpg"), f"raw_image_format must be 'png' or 'jpg', got {self.raw_image_format!r}")


def synthetic_intrinsics(height: int, width: int) -> np.ndarray:
    """KITTI 2011_09_26 rectified intrinsics scaled to (height, width): f and c multiplied (3x3 float64)."""
    ref_w, ref_h = KITTI_RAW_IMAGE_SIZE_BY_DATE["2011_09_26"]
    K = KITTI_RAW_INTRINSICS_BY_DATE["2011_09_26"].copy()
    K[0] *= width / ref_w
    K[1] *= height / ref_h
    return K


# --------------------------------------------------------------------------- scene model


@dataclass
class _Texture:
    """Solid texture: albedo palette (piecewise constant) + sum of sinusoids, values in grey levels."""

    palette: np.ndarray  # (M, 3) float32 base colours
    omega: np.ndarray  # (n, 3) float32 spatial frequencies, rad/m
    phase: np.ndarray  # (n,) float32
    amp: np.ndarray  # (n, 3) float32
    region_axis: int = 0
    region_period: float = 0.0  # > 0: palette index = floor(coord / period) mod M
    region_edges: Optional[np.ndarray] = None  # else: palette index = digitize(coord, edges)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Colours (3, N) float32 at points (3, N) in the texture's frame."""
        pts = points.astype(np.float32, copy=False)
        om = self.omega
        phase = np.multiply.outer(om[:, 0], pts[0])
        phase += np.multiply.outer(om[:, 1], pts[1])
        phase += np.multiply.outer(om[:, 2], pts[2])
        phase += self.phase[:, None]
        np.sin(phase, out=phase)
        colour = np.empty((3, pts.shape[1]), dtype=np.float32)
        term = np.empty(pts.shape[1], dtype=np.float32)
        for c in range(3):
            np.multiply(phase[0], self.amp[0, c], out=colour[c])
            for k in range(1, len(self.amp)):
                np.multiply(phase[k], self.amp[k, c], out=term)
                colour[c] += term
        if len(self.palette) == 1:
            colour += self.palette[0][:, None]
            return colour
        coord = points[self.region_axis]
        if self.region_period > 0:
            index = np.floor(coord / self.region_period).astype(np.int64) % len(self.palette)
        else:
            index = np.digitize(coord, self.region_edges)
        colour += self.palette[index].T
        return colour


@dataclass
class _Plane:
    axis: int
    offset: float
    face: int  # face code of the street-facing normal: axis * 2 + (normal sign > 0)
    texture: _Texture


@dataclass
class _Box:
    lo: np.ndarray  # (3,) world corner at frame 0
    hi: np.ndarray
    velocity: np.ndarray  # (3,) world translation per frame (zero: static)
    obj_id: int  # 0: static background, k >= 1: car k
    texture: _Texture

    def at(self, frame: int) -> Tuple[np.ndarray, np.ndarray]:
        shift = frame * self.velocity
        return self.lo + shift, self.hi + shift


@dataclass
class SyntheticScene:
    """One random street: geometry, textures and the camera trajectory (frames 0..num_frames-1)."""

    height: int
    width: int
    K: np.ndarray  # (3, 3) left = right intrinsics
    baseline_m: float
    planes: List[_Plane]
    boxes: List[_Box]
    rotations: np.ndarray  # (F, 3, 3) camera-to-world of the left camera
    centres: np.ndarray  # (F, 3) left camera centre in world coordinates
    seed_key: Tuple[int, ...] = ()

    @property
    def num_frames(self) -> int:
        return len(self.centres)

    def camera(self, frame: int, view: str = "left") -> Tuple[np.ndarray, np.ndarray]:
        """(R camera-to-world, centre) of the left or right camera at ``frame``."""
        if not 0 <= frame < self.num_frames:
            raise ValueError(f"frame must be in [0, {self.num_frames - 1}], got {frame}")
        R = self.rotations[frame]
        c = self.centres[frame]
        if view == "left":
            return R, c
        if view == "right":
            return R, c + R[:, 0] * self.baseline_m
        raise ValueError(f"view must be 'left' or 'right', got {view!r}")


def _yaw_matrix(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _random_texture(
    rng: np.random.Generator,
    palette: np.ndarray,
    contrast: float,
    max_freq: float,
    n: int = 16,
    min_freq: float = 0.4,
    chroma: float = 0.35,
    **region,
) -> _Texture:
    max_freq = max(max_freq, min_freq * 1.01)
    freqs = np.exp(rng.uniform(math.log(min_freq), math.log(max_freq), n))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Luminance amplitude grows slowly with frequency (fine detail for matching, still below the
    # band limit); a per-component colour tint adds chroma.
    lum = rng.uniform(0.5, 1.0, n) * (freqs / max_freq) ** 0.25
    lum *= contrast * math.sqrt(2.0) / math.sqrt(np.sum(lum ** 2))  # total luminance std ~ contrast
    tint = 1.0 + chroma * rng.uniform(-1.0, 1.0, size=(n, 3))
    return _Texture(
        palette=np.asarray(palette, dtype=np.float32).reshape(-1, 3),
        omega=(freqs[:, None] * dirs).astype(np.float32),
        phase=rng.uniform(0.0, 2.0 * math.pi, n).astype(np.float32),
        amp=(lum[:, None] * tint).astype(np.float32),
        **region,
    )


def _boxes_overlap(a_lo, a_hi, b_lo, b_hi, margin: float) -> bool:
    return bool(np.all(a_lo[[0, 2]] - margin < b_hi[[0, 2]]) and np.all(b_lo[[0, 2]] - margin < a_hi[[0, 2]]))


def make_scene(config: SyntheticConfig, kind: str, index: int, num_frames: Optional[int] = None) -> SyntheticScene:
    """Random scene ``index`` of stream ``kind`` ('raw' or 'kitti2015'), deterministic from ``config.seed``.

    ``num_frames`` defaults to ``frames_per_sequence`` for 'raw' and 2 for 'kitti2015'.
    """
    streams = {"raw": 0, "kitti2015": 1}
    if kind not in streams:
        raise ValueError(f"kind must be 'raw' or 'kitti2015', got {kind!r}")
    if num_frames is None:
        num_frames = config.frames_per_sequence if kind == "raw" else 2
    key = (int(config.seed), streams[kind], int(index))
    rng = np.random.default_rng(np.random.SeedSequence(list(key)))
    fmax = config.max_texture_freq
    h = _CAMERA_HEIGHT_M

    # Camera trajectory: forward at constant speed, heading theta_i = A sin(2 pi i / T + phi).
    speed = rng.uniform(config.min_ego_speed, config.max_ego_speed)
    amp = math.radians(config.max_yaw_deg) * rng.uniform(0.3, 1.0)
    period = rng.uniform(25.0, 60.0)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    thetas = amp * np.sin(2.0 * math.pi * np.arange(num_frames) / period + phi)
    rotations = np.stack([_yaw_matrix(th) for th in thetas])
    centres = np.zeros((num_frames, 3))
    for i in range(1, num_frames):
        heading = 0.5 * (thetas[i - 1] + thetas[i])
        centres[i] = centres[i - 1] + speed * np.array([math.sin(heading), 0.0, math.cos(heading)])
    # World = camera frame of frame 0: rotate the whole trajectory so that frame 0 has R = I.
    R0 = rotations[0].copy()
    rotations = np.einsum("ij,fjk->fik", R0.T, rotations)
    centres = centres @ R0  # (R0^T c^T)^T
    max_travel = float(np.abs(centres[:, 0]).max(initial=0.0))
    if max_travel > 1.0:  # keep the ego camera in its lane
        centres[:, 0] *= 1.0 / max_travel

    # Static planes.
    x_left = -rng.uniform(_MIN_WALL_OFFSET_M, _MAX_WALL_OFFSET_M)
    x_right = rng.uniform(_MIN_WALL_OFFSET_M, _MAX_WALL_OFFSET_M)
    z_far = config.far_wall_depth * rng.uniform(0.85, 1.0)
    pavement = rng.uniform(5.0, min(-x_left, x_right) - 1.0)
    road_grey = rng.uniform(70, 110)
    road_palette = np.array([[rng.uniform(120, 170)] * 3, [road_grey, road_grey, road_grey * 1.04],
                             [rng.uniform(120, 170)] * 3]) * (1 + 0.06 * rng.uniform(-1, 1, (3, 3)))
    ground_tex = _random_texture(rng, road_palette, 32.0, fmax, chroma=0.15,
                                 region_axis=0, region_edges=np.array([-pavement, pavement]))

    def facade_texture() -> _Texture:
        palette = rng.uniform(60, 200, size=(4, 3))
        return _random_texture(rng, palette, 45.0, fmax, region_axis=2, region_period=float(rng.uniform(6.0, 14.0)))

    planes = [
        _Plane(1, h, 2, ground_tex),  # normal -y (up)
        _Plane(0, x_left, 1, facade_texture()),  # normal +x
        _Plane(0, x_right, 0, facade_texture()),  # normal -x
        _Plane(2, z_far, 4,  # normal -z
               _random_texture(rng, rng.uniform(110, 190, size=(1, 3)), 45.0, fmax, region_axis=0)),
    ]

    boxes: List[_Box] = []
    # Static obstacles between the pavement edge and the facades.
    for _ in range(config.num_static_boxes):
        side = rng.choice([-1.0, 1.0])
        wall = x_left if side < 0 else x_right
        size = np.array([rng.uniform(0.6, 2.0), rng.uniform(0.8, 3.0), rng.uniform(0.6, 5.0)])
        inner = _LANE_OFFSET_M + 1.8
        room = abs(wall) - inner - size[0]
        if room <= 0.1:
            continue
        x_near = inner + rng.uniform(0.0, room)
        x_lo = x_near if side > 0 else -x_near - size[0]
        z_lo = rng.uniform(4.0, z_far - 8.0)
        lo = np.array([x_lo, h - size[1], z_lo])
        boxes.append(_Box(lo, lo + size, np.zeros(3), 0,
                          _random_texture(rng, rng.uniform(50, 210, size=(1, 3)), 45.0, fmax)))

    # Moving cars, rejected until they overlap nothing in any frame.
    car_id = 0
    attempts = 0
    while car_id < config.num_cars and attempts < 50 * max(config.num_cars, 1):
        attempts += 1
        size = np.array([rng.uniform(1.6, 1.9), rng.uniform(1.4, 1.7), rng.uniform(3.8, 4.6)])
        lane = rng.choice([-1, 0, 1], p=[0.4, 0.2, 0.4])
        x_c = lane * _LANE_OFFSET_M + rng.uniform(-0.35, 0.35)
        if lane == 0:  # ego lane: ahead and driving away, never reaches the camera
            z_lo = rng.uniform(10.0, z_far - 20.0)
            vel = np.array([rng.uniform(-0.03, 0.03), 0.0, speed + rng.uniform(0.1, 0.5)])
        else:
            z_lo = rng.uniform(6.0, z_far - 12.0)
            vel = np.array([rng.uniform(-0.05, 0.05), 0.0, rng.uniform(-1.0, 1.0) * config.max_car_speed])
        lo = np.array([x_c - size[0] / 2, h - size[1], z_lo])
        hi = lo + size
        ok = True
        for f in range(num_frames):
            a_lo, a_hi = lo + f * vel, hi + f * vel
            if a_hi[2] > z_far - 2.0 or a_lo[0] < x_left + 0.5 or a_hi[0] > x_right - 0.5:
                ok = False
            cam = centres[f]
            if a_lo[0] - 1.0 < cam[0] < a_hi[0] + 1.0 and a_lo[2] - 2.0 < cam[2] < a_hi[2] + 2.0:
                ok = False
            for other in boxes:
                b_lo, b_hi = other.at(f)
                if _boxes_overlap(a_lo, a_hi, b_lo, b_hi, 0.3):
                    ok = False
            if not ok:
                break
        if not ok:
            continue
        car_id += 1
        colour = rng.uniform(30, 230, size=(1, 3))
        boxes.append(_Box(lo, hi, vel, car_id, _random_texture(rng, colour, 40.0, fmax)))

    return SyntheticScene(
        height=config.height, width=config.width, K=synthetic_intrinsics(config.height, config.width),
        baseline_m=float(config.baseline_m), planes=planes, boxes=boxes, rotations=rotations, centres=centres,
        seed_key=key,
    )


# --------------------------------------------------------------------------- ray casting
#
# Everything below works on "structure of arrays" (3, N) coordinates: numpy's small-matrix
# products go through a multi-threaded BLAS that is slow on shared machines, so rotations and
# texture sums are written as row operations on contiguous arrays instead.


def _rotate(R: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """R @ vectors for (3, N) vectors, without BLAS."""
    out = np.empty_like(vectors)
    for i in range(3):
        out[i] = R[i, 0] * vectors[0] + R[i, 1] * vectors[1] + R[i, 2] * vectors[2]
    return out


@dataclass
class _Hits:
    t: np.ndarray  # (N,) ray parameter of the nearest hit (inf: none)
    surface: np.ndarray  # (N,) int32: planes first, then boxes; -1: none
    face: np.ndarray  # (N,) int8 face code of the hit (axis * 2 + (normal sign > 0))


def _cast(scene: SyntheticScene, frame: int, origin: np.ndarray, R: np.ndarray, dirs_cam: np.ndarray) -> _Hits:
    """Nearest hit along origin + t * (R @ d) for camera-frame directions d (3, N) with d_z > 0.

    The arithmetic runs in the dtype of ``dirs_cam`` (float32 for colours, float64 for GT).
    """
    dtype = dirs_cam.dtype
    n = dirs_cam.shape[1]
    dirs = _rotate(R.astype(dtype), dirs_cam)
    o = origin.astype(dtype)
    best_t = np.full(n, np.inf, dtype=dtype)
    best_s = np.full(n, -1, dtype=np.int32)
    face = np.zeros(n, dtype=np.int8)
    eps = dtype.type(1e-6)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for s, plane in enumerate(scene.planes):
            t = (dtype.type(plane.offset) - o[plane.axis]) / dirs[plane.axis]
            hit = (t > eps) & (t < best_t)
            np.copyto(best_t, t, where=hit)
            best_s[hit] = s
            face[hit] = plane.face
        # Screen-space culling: only rays whose camera-frame slopes (x/z, y/z) fall in the box's
        # projected bounding rectangle can hit it.
        slope_x = dirs_cam[0] / dirs_cam[2]
        slope_y = dirs_cam[1] / dirs_cam[2]
        for b, box in enumerate(scene.boxes):
            lo, hi = box.at(frame)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            cc = (corners - origin) @ R  # camera frame (8 points)
            if cc[:, 2].max() <= 0:
                continue  # entirely behind the camera: rays with d_z > 0 cannot reach it
            if cc[:, 2].min() > 1e-3:
                sx, sy = cc[:, 0] / cc[:, 2], cc[:, 1] / cc[:, 2]
                pad = 1e-5
                inside = (slope_x >= sx.min() - pad) & (slope_x <= sx.max() + pad)
                inside &= (slope_y >= sy.min() - pad) & (slope_y <= sy.max() + pad)
                idx = np.nonzero(inside)[0]
                if idx.size == 0:
                    continue
                d = dirs[:, idx]
            else:
                idx = None
                d = dirs
            t_near = None
            for a in range(3):
                inv = 1.0 / d[a]
                t1 = (dtype.type(lo[a]) - o[a]) * inv
                t2 = (dtype.type(hi[a]) - o[a]) * inv
                tmin = np.fmin(t1, t2)  # NaN (ray in the face plane) is ignored
                tmax = np.fmax(t1, t2)
                if t_near is None:
                    t_near, t_far = tmin, tmax
                    axis = np.zeros(tmin.shape, dtype=np.int8)
                else:
                    later = tmin > t_near
                    axis[later] = a
                    t_near = np.fmax(t_near, tmin)
                    t_far = np.fmin(t_far, tmax)
            current = best_t if idx is None else best_t[idx]
            hit = (t_near <= t_far) & (t_near > eps) & (t_near < current)
            sel = np.nonzero(hit)[0] if idx is None else idx[hit]
            best_t[sel] = t_near[hit]
            best_s[sel] = len(scene.planes) + b
            ax = axis[hit]
            d_ax = np.choose(ax, [d[0][hit], d[1][hit], d[2][hit]])
            face[sel] = ax * 2 + (d_ax < 0)  # the outward normal opposes the ray
    return _Hits(best_t, best_s, face)


def _face_shading() -> np.ndarray:
    table = np.zeros(6, dtype=np.float32)
    for code in range(6):
        normal = np.zeros(3)
        normal[code // 2] = 1.0 if code % 2 else -1.0
        table[code] = _AMBIENT + _DIFFUSE * max(0.0, float(normal @ _LIGHT))
    return table


_FACE_SHADING = _face_shading()


def _shade_colour(scene: SyntheticScene, frame: int, points: np.ndarray, hits: _Hits) -> np.ndarray:
    """Shaded colours (3, N) float32 of hit points (3, N) in world coordinates at ``frame``."""
    colour = np.zeros(points.shape, dtype=np.float32)
    n_planes = len(scene.planes)
    for s in np.unique(hits.surface):
        if s < 0:
            continue
        idx = np.nonzero(hits.surface == s)[0]
        local = points[:, idx]
        if s < n_planes:
            tex = scene.planes[s].texture
        else:
            box = scene.boxes[s - n_planes]
            tex = box.texture
            local = local - (frame * box.velocity).astype(points.dtype)[:, None]  # texture fixed on the box
        colour[:, idx] = tex(local) * _FACE_SHADING[hits.face[idx]]
    return colour


def _pixel_dirs(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions K^-1 [u, v, 1] as (3, N) (z = 1, so the ray parameter is the depth)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - K[0, 1] * y) / fx
    return np.stack([x, y, np.ones_like(u)], axis=0)


# --------------------------------------------------------------------------- rendering


def render_frame(
    scene: SyntheticScene,
    frame: int,
    view: str = "left",
    supersample: int = 3,
    noise_std: float = 0.0,
    exposure_gain: float = 1.0,
    rng: Optional[np.random.Generator] = None,
) -> np.ndarray:
    """Render the left or right image of ``frame``: uint8 HxWx3 RGB.

    Colours are averaged over ``supersample``^2 stratified sub-pixel samples (box filter over the
    pixel); then multiplied by ``exposure_gain``, Gaussian noise of ``noise_std`` grey levels is
    added (needs ``rng``), and the result is rounded and clipped to [0, 255].
    """
    R, c = scene.camera(frame, view)
    H, W, S = scene.height, scene.width, int(supersample)
    offsets = ((np.arange(S) - (S - 1) / 2.0) / S).astype(np.float32)
    ov, ou = np.meshgrid(offsets, offsets, indexing="ij")
    ou, ov = ou.reshape(-1), ov.reshape(-1)
    image = np.zeros((H, W, 3), dtype=np.float32)
    rows_per_chunk = max(1, _SAMPLES_PER_CHUNK // (W * S * S))
    cols = np.arange(W, dtype=np.float32)
    K = scene.K
    c32 = c.astype(np.float32)
    R32 = R.astype(np.float32)
    for r0 in range(0, H, rows_per_chunk):
        rows = np.arange(r0, min(H, r0 + rows_per_chunk), dtype=np.float32)
        vv, uu = np.meshgrid(rows, cols, indexing="ij")  # (h, W)
        u = (uu.reshape(-1, 1) + ou).reshape(-1)
        v = (vv.reshape(-1, 1) + ov).reshape(-1)
        dirs_cam = _pixel_dirs(K, u, v).astype(np.float32)
        hits = _cast(scene, frame, c, R, dirs_cam)
        points = _rotate(R32, dirs_cam * hits.t) + c32[:, None]
        colour = _shade_colour(scene, frame, points, hits)
        image[r0:r0 + len(rows)] = colour.reshape(3, len(rows), W, S * S).mean(axis=3).transpose(1, 2, 0)
    if exposure_gain != 1.0:
        image *= np.float32(exposure_gain)
    if noise_std > 0:
        if rng is None:
            raise ValueError("render_frame: noise_std > 0 needs an rng (np.random.Generator)")
        image += rng.normal(0.0, noise_std, size=image.shape).astype(np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _visible(scene: SyntheticScene, frame: int, view: str, points_world: np.ndarray) -> np.ndarray:
    """True where the nearest surface along the ray to each world point (3, N) is the point itself."""
    R, c = scene.camera(frame, view)
    dirs_cam = _rotate(R.T.copy(), points_world - c[:, None])
    ok = dirs_cam[2] > 1e-3
    out = np.zeros(points_world.shape[1], dtype=bool)
    idx = np.nonzero(ok)[0]
    if idx.size:
        hits = _cast(scene, frame, c, R, np.ascontiguousarray(dirs_cam[:, idx]))
        out[idx] = hits.t >= 1.0 - _VISIBILITY_TOL
    return out


def render_gt(scene: SyntheticScene, frame: int = 0) -> Dict[str, np.ndarray]:
    """Exact ground truth of the pair (frame, frame + 1) at the left frame-t pixel centres.

    Computed in float64, returned as float32 unless noted: ``depth`` (H, W) metres; ``sf``
    (H, W, 3) metres; ``disp0`` = f_x b / Z and ``disp1`` = f_x b / (Z + sf_z) (px); ``flow``
    (H, W, 2) px; ``obj_map`` uint8 (0 background, k = car k); bool masks ``valid_occ_0`` (all
    pixels), ``valid_occ_1`` (the moved point is more than 0.1 m in front of the t+1 camera and
    inside the KITTI PNG range, |flow| < 511 px and d < 255 px), ``valid_noc_0`` (visible in the
    right view of t, inside the image), ``valid_flow_noc`` (valid_occ_1 and visible in the left
    view of t+1, inside the image), ``valid_noc_1`` (valid_flow_noc and visible in the right view
    of t+1, inside the image). Visibility re-casts a ray from the other camera towards the exact
    3-D point and compares the nearest hit's distance with the point's.
    """
    if not 0 <= frame < scene.num_frames - 1:
        raise ValueError(f"render_gt needs frame and frame + 1 in the scene: frame must be in [0, {scene.num_frames - 2}]")
    H, W = scene.height, scene.width
    K = scene.K
    fx, b = K[0, 0], scene.baseline_m
    vv, uu = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    u, v = uu.reshape(-1), vv.reshape(-1)
    R0, c0 = scene.camera(frame, "left")
    dirs_cam = _pixel_dirs(K, u, v)
    hits = _cast(scene, frame, c0, R0, dirs_cam)
    if not np.all(np.isfinite(hits.t)):
        raise RuntimeError("synthetic scene has pixels that hit no surface; this is a bug of the scene generator")
    depth = hits.t
    P = dirs_cam * depth  # camera frame of t, (3, N)
    Pw = _rotate(R0, P) + c0[:, None]
    n_planes = len(scene.planes)
    obj = np.zeros(len(u), dtype=np.uint8)
    velocity = np.zeros((3, len(u)))
    for bi, box in enumerate(scene.boxes):
        m = hits.surface == n_planes + bi
        obj[m] = box.obj_id
        velocity[:, m] = box.velocity[:, None]
    Pw1 = Pw + velocity
    R1, c1 = scene.camera(frame + 1, "left")
    P1 = _rotate(R1.T.copy(), Pw1 - c1[:, None])  # camera frame of t+1
    sf = P1 - P
    z1 = P1[2]
    front = z1 > 0.1
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = _rotate(K, P1)
        u1 = proj[0] / proj[2]
        v1 = proj[1] / proj[2]
        disp1 = fx * b / z1
    flow = np.stack([u1 - u, v1 - v], axis=1)
    disp0 = fx * b / depth
    valid_occ_1 = front & np.all(np.abs(flow) < 511.0, axis=1) & (disp1 < 255.0) & np.isfinite(disp1)
    flow = np.where(valid_occ_1[:, None], flow, 0.0)
    disp1 = np.where(valid_occ_1, disp1, 0.0)

    inside_r0 = (u - disp0 >= 0) & (u - disp0 <= W - 1)
    valid_noc_0 = inside_r0 & _visible(scene, frame, "right", Pw)
    valid_flow_noc = valid_occ_1 & (u1 >= 0) & (u1 <= W - 1) & (v1 >= 0) & (v1 <= H - 1)
    idx = np.nonzero(valid_flow_noc)[0]
    valid_flow_noc[idx] = _visible(scene, frame + 1, "left", Pw1[:, idx])
    valid_noc_1 = valid_flow_noc & (u1 - disp1 >= 0) & (u1 - disp1 <= W - 1)
    idx = np.nonzero(valid_noc_1)[0]
    valid_noc_1[idx] = _visible(scene, frame + 1, "right", Pw1[:, idx])

    def img(x, dtype=np.float32):
        return x.reshape((H, W) + x.shape[1:]).astype(dtype)

    return {
        "depth": img(depth),
        "sf": img(sf.T),
        "disp0": img(disp0),
        "disp1": img(disp1),
        "flow": img(flow),
        "obj_map": img(obj, np.uint8),
        "valid_occ_0": np.ones((H, W), dtype=bool),
        "valid_occ_1": img(valid_occ_1, bool),
        "valid_noc_0": img(valid_noc_0, bool),
        "valid_flow_noc": img(valid_flow_noc, bool),
        "valid_noc_1": img(valid_noc_1, bool),
    }


def _image_rng(config: SyntheticConfig, key: Tuple[int, ...], frame: int, view: str) -> Tuple[float, np.random.Generator]:
    rng = np.random.default_rng(np.random.SeedSequence(list(key) + [2, frame, 0 if view == "left" else 1]))
    gain = 1.0 + (rng.uniform(-config.exposure_jitter, config.exposure_jitter) if config.exposure_jitter > 0 else 0.0)
    return gain, rng


def _render_view(config: SyntheticConfig, scene: SyntheticScene, frame: int, view: str) -> np.ndarray:
    gain, rng = _image_rng(config, scene.seed_key, frame, view)
    return render_frame(scene, frame, view, config.supersample, config.noise_std, gain, rng)


def render_pair(scene: SyntheticScene, frame: int = 0, config: Optional[SyntheticConfig] = None) -> Dict[str, np.ndarray]:
    """Images and GT of the pair (frame, frame + 1): :func:`render_gt` plus uint8 RGB
    ``image_2_10``, ``image_2_11`` (left t, t+1) and ``image_3_10``, ``image_3_11`` (right t, t+1).

    ``config`` supplies supersampling, noise and exposure jitter (defaults: 3x3, none)."""
    config = config if config is not None else SyntheticConfig(height=scene.height, width=scene.width)
    out = render_gt(scene, frame)
    for cam, view in (("2", "left"), ("3", "right")):
        for tag, f in (("10", frame), ("11", frame + 1)):
            out[f"image_{cam}_{tag}"] = _render_view(config, scene, f, view)
    return out


# --------------------------------------------------------------------------- dataset writer


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path, suffix=".npy") as tmp:
        np.save(tmp, array)


def make_synthetic(out_dir: PathLike, config: Optional[SyntheticConfig] = None) -> Dict[str, object]:
    """Render a synthetic KITTI-format dataset under ``out_dir``; returns a summary dict.

    Layout (every file written atomically; PNG images lossless unless ``raw_image_format='jpg'``)::

        out/synthetic_config.json                      the SyntheticConfig used
        out/raw/<date>/calib_cam_to_cam.txt            KITTI raw per-date calibration
        out/raw/<date>/<date>_drive_XXXX_sync/image_02/data/0000000000.png   left  (XXXX = 0001..)
        out/raw/<date>/<date>_drive_XXXX_sync/image_03/data/0000000000.png   right
        out/raw/train_files.txt                        "<drive> <10-digit frame>", frames 0..n-2
        out/kitti2015/training/image_2/XXXXXX_10.png, XXXXXX_11.png          left t, t+1
        out/kitti2015/training/image_3/XXXXXX_10.png, XXXXXX_11.png          right t, t+1
        out/kitti2015/training/disp_occ_0/XXXXXX_10.png   disparity of t (px, uint16 * 256); all pixels
        out/kitti2015/training/disp_noc_0/XXXXXX_10.png   ... where visible in the right view of t
        out/kitti2015/training/disp_occ_1/XXXXXX_10.png   f b / (Z + sf_z) at frame-t pixels
        out/kitti2015/training/disp_noc_1/XXXXXX_10.png   ... where visible in left and right of t+1
        out/kitti2015/training/flow_occ/XXXXXX_10.png     optical flow t -> t+1 (KITTI 16-bit RGB)
        out/kitti2015/training/flow_noc/XXXXXX_10.png     ... where visible in the left view of t+1
        out/kitti2015/training/obj_map/XXXXXX_10.png      uint8: 0 background, k = car k
        out/kitti2015/training/calib_cam_to_cam/XXXXXX.txt   same keys as the raw calib file
        out/kitti2015/training/depth_gt/XXXXXX.npy        extension: float32 (H, W) depth of t, metres
        out/kitti2015/training/sf_gt/XXXXXX.npy           extension: float32 (H, W, 3) scene flow, metres

    ``*_occ`` maps are valid wherever the GT exists: every pixel for disp_occ_0, and every pixel
    whose moved point is in front of the t+1 camera and inside the PNG range for flow_occ /
    disp_occ_1 (targets outside the image included, as in KITTI). The per-frame calib files
    use the same ``calib_cam_to_cam`` keys as KITTI raw (P_rect_02 = [K | 0],
    P_rect_03 = [K | (-f b, 0, 0)]); KITTI's own 2015 calib folder is
    ``data_scene_flow_calib/training/calib_cam_to_cam``. Synthetic widths are not KITTI widths,
    so loaders must read these files rather than the width -> date table.

    ``out_dir`` must be new, empty, or a dataset made with the same configuration (which is then
    re-rendered in place, bit for bit); anything else raises ValueError so that stale files of
    another configuration never mix in. Files are bitwise reproducible from the configuration on
    one machine (numpy's float32 ``sin`` may differ in the last bit between CPU instruction sets).
    """
    config = config if config is not None else SyntheticConfig()
    if not isinstance(config, SyntheticConfig):
        raise TypeError(f"config must be a SyntheticConfig, got {type(config).__name__}")
    start = time.perf_counter()
    out = Path(out_dir)
    config_text = json.dumps(dataclasses.asdict(config), indent=2, sort_keys=True) + "\n"
    marker = out / "synthetic_config.json"
    if out.is_dir() and any(out.iterdir()):
        if not marker.is_file():
            raise ValueError(f"{out} is not empty and holds no synthetic_config.json: choose a new or empty output directory")
        if marker.read_text(encoding="utf-8") != config_text:
            raise ValueError(
                f"{out} holds a synthetic dataset made with a different configuration ({marker}); "
                "stale files could mix into the new one: choose a new or empty output directory"
            )
    out.mkdir(parents=True, exist_ok=True)
    K = synthetic_intrinsics(config.height, config.width)
    size_wh = (config.width, config.height)
    atomic_write_text(marker, config_text)

    # KITTI raw drives.
    date = config.raw_date
    raw_root = out / "raw"
    drives: List[str] = []
    split_lines: List[str] = []
    if config.num_sequences > 0:
        write_calib_cam_to_cam(raw_root / date / "calib_cam_to_cam.txt", K, K, config.baseline_m, size_wh)
    for s in range(config.num_sequences):
        scene = make_scene(config, "raw", s)
        drive = f"{date}_drive_{s + 1:04d}_sync"
        drives.append(drive)
        for f in range(scene.num_frames):
            for cam, view in (("image_02", "left"), ("image_03", "right")):
                path = raw_root / date / drive / cam / "data" / f"{f:010d}.{config.raw_image_format}"
                write_image(path, _render_view(config, scene, f, view))
        split_lines += [f"{drive} {f:010d}" for f in range(scene.num_frames - 1)]
    if config.num_sequences > 0:
        atomic_write_text(raw_root / "train_files.txt", "".join(line + "\n" for line in split_lines))

    # KITTI Scene Flow 2015 training pairs.
    train = out / "kitti2015" / "training"
    cars_per_pair: List[int] = []
    for i in range(config.num_kitti2015_pairs):
        scene = make_scene(config, "kitti2015", i)
        cars_per_pair.append(sum(1 for bx in scene.boxes if bx.obj_id > 0))
        pair = render_pair(scene, 0, config)
        name = f"{i:06d}"
        for cam in ("2", "3"):
            for tag in ("10", "11"):
                write_image(train / f"image_{cam}" / f"{name}_{tag}.png", pair[f"image_{cam}_{tag}"])
        write_disparity_png(train / "disp_occ_0" / f"{name}_10.png", pair["disp0"], pair["valid_occ_0"])
        write_disparity_png(train / "disp_noc_0" / f"{name}_10.png", pair["disp0"], pair["valid_noc_0"])
        write_disparity_png(train / "disp_occ_1" / f"{name}_10.png", pair["disp1"], pair["valid_occ_1"])
        write_disparity_png(train / "disp_noc_1" / f"{name}_10.png", pair["disp1"], pair["valid_noc_1"])
        write_flow_png(train / "flow_occ" / f"{name}_10.png", pair["flow"], pair["valid_occ_1"])
        write_flow_png(train / "flow_noc" / f"{name}_10.png", pair["flow"], pair["valid_flow_noc"])
        atomic_save_png(train / "obj_map" / f"{name}_10.png", pair["obj_map"])
        write_calib_cam_to_cam(train / "calib_cam_to_cam" / f"{name}.txt", K, K, config.baseline_m, size_wh)
        if config.write_gt_npy:
            _save_npy(train / "depth_gt" / f"{name}.npy", pair["depth"])
            _save_npy(train / "sf_gt" / f"{name}.npy", pair["sf"])

    return {
        "out_dir": str(out),
        "config": dataclasses.asdict(config),
        "image_size_hw": (config.height, config.width),
        "K": K.tolist(),
        "baseline_m": float(config.baseline_m),
        "raw_root": str(raw_root),
        "raw_date": date,
        "raw_drives": drives,
        "raw_frames": config.num_sequences * config.frames_per_sequence,
        "train_split": str(raw_root / "train_files.txt") if config.num_sequences > 0 else None,
        "train_pairs": len(split_lines),
        "kitti2015_root": str(out / "kitti2015"),
        "kitti2015_pairs": config.num_kitti2015_pairs,
        "cars_per_pair": cars_per_pair,
        "seconds": time.perf_counter() - start,
    }
