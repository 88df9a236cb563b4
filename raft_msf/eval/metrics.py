"""KITTI Scene Flow 2015 metrics (D1, D2, Fl, SF outliers, EPE) and monocular depth metrics.

Scene-flow metrics follow the official KITTI devkit and REFERENCE.md §7.2:

* a disparity pixel is an outlier when ``|d_pred - d_gt| > 3 px`` AND ``|d_pred - d_gt| / d_gt > 5 %``
  (:data:`OUTLIER_ABS_PX`, :data:`OUTLIER_REL`); a flow pixel likewise with the end-point error and the
  GT flow magnitude. Both comparisons are strict: an error of exactly 3 px, or exactly 5 %, is not
  an outlier.
* D1 is counted over the valid pixels of ``disp_occ_0``, D2 over ``disp_occ_1``, Fl over ``flow_occ``;
  SF marks a pixel as an outlier when it is one in D1, D2 or Fl, counted over the intersection of the
  three valid masks. ``-noc`` variants use the ``*_noc`` masks, ``-bg``/``-fg`` split by
  ``obj_map > 0`` (foreground) when the maps are given.
* Results are POOLED over the dataset: outlier counts and valid-pixel counts are summed over all
  images and divided at the end (what the devkit and, through its 91875.68 constant, Self-Mono-SF /
  RAFT-MSF report). EPEs are pooled the same way (sum of errors / number of valid pixels).

Depth metrics (abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3; Monodepth ``compute_errors``) are
computed per image over its masked pixels and then averaged over images (``pooling="image"``, the
default) -- this is what the reference evaluators do (``Eval_MonoDepth_Eigen`` and the ``d_abs`` /
``d_sq`` of ``Eval_SceneFlow_KITTI_Train`` run with batch size 1 and the framework averages the
per-batch values). ``pooling="pixel"`` pools over all pixels instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Tuple, Union

import numpy as np

from ..geometry import KITTI_BASELINE_M, MAX_DEPTH_M, MIN_DEPTH_M

__all__ = [
    "OUTLIER_ABS_PX",
    "OUTLIER_REL",
    "DEPTH_METRIC_NAMES",
    "SCENE_FLOW_METRIC_NAMES",
    "outlier_mask",
    "disparity_outliers",
    "flow_outliers",
    "compute_depth_errors",
    "disparity_to_depth_np",
    "DepthMetricAccumulator",
    "SceneFlowMetricAccumulator",
    "project_velodyne_to_depth",
    "read_calib_txt",
    "eigen_depth_metrics",
]

#: Absolute outlier threshold in pixels (KITTI devkit ABS_THRESH).
OUTLIER_ABS_PX = 3.0
#: Relative outlier threshold (KITTI devkit REL_THRESH): 5 % of the GT magnitude.
OUTLIER_REL = 0.05

#: The outlier metrics, in the order they are printed.
SCENE_FLOW_METRIC_NAMES = ("D1", "D2", "Fl", "SF")
#: Depth metric keys, Monodepth order.
DEPTH_METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")



def _np(x, dtype=np.float64) -> np.ndarray:
    """numpy copy-free view of a tensor/array, squeezed of leading singleton batch/channel dims."""
    if x is None:
        return None
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x.astype(dtype, copy=False) if dtype is not None else x


def _squeeze_map(x, name: str, dtype=np.float64) -> np.ndarray:
    """(H, W) from (H, W), (1, H, W) or (1, 1, H, W)."""
    a = _np(x, dtype)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) map (or (1, 1, H, W)), got shape {tuple(_np(x, None).shape)}")
    return a


def _flow_map(x, name: str) -> np.ndarray:
    """(H, W, 2) from (H, W, 2), (2, H, W) or (1, 2, H, W)."""
    a = _np(x)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[-1] != 2 and a.shape[0] == 2:
        a = np.moveaxis(a, 0, -1)
    if a.ndim != 3 or a.shape[-1] != 2:
        raise ValueError(f"{name} must be an (H, W, 2) flow (or (2, H, W) / (1, 2, H, W)), got shape {a.shape}")
    return a


def outlier_mask(
    err: np.ndarray, gt_mag: np.ndarray, abs_thresh: float = OUTLIER_ABS_PX, rel_thresh: float = OUTLIER_REL
) -> np.ndarray:
    """KITTI outlier rule: ``err > abs_thresh`` AND ``err / gt_mag > rel_thresh`` (both strict).

    A zero GT magnitude makes the relative error infinite (as in the devkit), so only the absolute
    test decides there.
    """
    err = np.asarray(err, dtype=np.float64)
    gt_mag = np.abs(np.asarray(gt_mag, dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(gt_mag > 0, err / np.where(gt_mag > 0, gt_mag, 1.0), np.inf)
    return (err > abs_thresh) & (rel > rel_thresh)


def disparity_outliers(pred: np.ndarray, gt: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(abs error, outlier mask) of a disparity map in pixels; evaluate only where GT is valid."""
    err = np.abs(np.asarray(pred, np.float64) - np.asarray(gt, np.float64))
    return err, outlier_mask(err, gt)


def flow_outliers(pred: np.ndarray, gt: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(end-point error, outlier mask) of an (H, W, 2) flow in pixels."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    epe = np.sqrt(((pred - gt) ** 2).sum(-1))
    mag = np.sqrt((gt**2).sum(-1))
    return epe, outlier_mask(epe, mag)


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> Dict[str, float]:
    """Monodepth ``compute_errors`` over 1-D arrays of GT and predicted depth (both > 0)."""
    gt = np.asarray(gt, np.float64).ravel()
    pred = np.asarray(pred, np.float64).ravel()
    if gt.size == 0:
        raise ValueError("compute_depth_errors needs at least one valid pixel")
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def disparity_to_depth_np(disp_px: np.ndarray, fx: float, baseline: float = KITTI_BASELINE_M) -> np.ndarray:
    """Depth f_x·b/d for d > 0 (0 where d <= 0), float64."""
    d = np.asarray(disp_px, np.float64)
    out = np.zeros_like(d)
    pos = d > 0
    out[pos] = fx * baseline / d[pos]
    return out


class DepthMetricAccumulator:
    """Depth metrics over a dataset.

    Args:
        min_depth, max_depth: predictions are clamped to this range; GT pixels outside the open
            interval (min_depth, max_depth) are ignored when ``mask_gt_range`` (the Eigen protocol).
        pooling: ``"image"`` (per-image metrics averaged over images, the reference protocol) or
            ``"pixel"`` (all valid pixels of the dataset pooled).
        mask_gt_range: whether to drop GT outside (min_depth, max_depth). The reference KITTI-split
            evaluation does not (it only clamps the prediction); the Eigen evaluation does.
    """

    def __init__(
        self,
        min_depth: float = MIN_DEPTH_M,
        max_depth: float = MAX_DEPTH_M,
        pooling: str = "image",
        mask_gt_range: bool = True,
    ) -> None:
        if pooling not in ("image", "pixel"):
            raise ValueError(f"pooling must be 'image' or 'pixel', got {pooling!r}")
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.pooling = pooling
        self.mask_gt_range = bool(mask_gt_range)
        self.reset()

    def reset(self) -> None:
        self._per_image: List[Dict[str, float]] = []
        self._n_pixels = 0
        # pixel pooling: sums of abs_rel, sq_rel, sq err, sq log err, a1..a3 counts
        self._sums = dict.fromkeys(DEPTH_METRIC_NAMES, 0.0)
        self.num_skipped = 0

    def update(self, pred_depth, gt_depth, valid=None) -> Optional[Dict[str, float]]:
        """Add one image; returns its metrics (None when it has no valid pixel, counted in num_skipped)."""
        pred = _squeeze_map(pred_depth, "pred_depth")
        gt = _squeeze_map(gt_depth, "gt_depth")
        if pred.shape != gt.shape:
            raise ValueError(f"pred_depth {pred.shape} and gt_depth {gt.shape} must have the same shape")
        mask = gt > 0
        if valid is not None:
            v = _squeeze_map(valid, "valid", dtype=bool)
            if v.shape != gt.shape:
                raise ValueError(f"valid {v.shape} must have the shape of gt_depth {gt.shape}")
            mask &= v
        if self.mask_gt_range:
            mask &= (gt > self.min_depth) & (gt < self.max_depth)
        if not mask.any():
            self.num_skipped += 1
            return None
        g = gt[mask]
        p = np.clip(pred[mask], self.min_depth, self.max_depth)
        errs = compute_depth_errors(g, p)
        self._per_image.append(errs)
        n = g.size
        self._n_pixels += n
        self._sums["abs_rel"] += errs["abs_rel"] * n
        self._sums["sq_rel"] += errs["sq_rel"] * n
        self._sums["rmse"] += errs["rmse"] ** 2 * n
        self._sums["rmse_log"] += errs["rmse_log"] ** 2 * n
        for k in ("a1", "a2", "a3"):
            self._sums[k] += errs[k] * n
        return errs

    @property
    def num_images(self) -> int:
        return len(self._per_image)

    def compute(self) -> Dict[str, float]:
        """Metrics dict with the keys of :data:`DEPTH_METRIC_NAMES` (NaN when nothing was added)."""
        if not self._per_image:
            return {k: math.nan for k in DEPTH_METRIC_NAMES}
        if self.pooling == "image":
            return {k: float(np.mean([e[k] for e in self._per_image])) for k in DEPTH_METRIC_NAMES}
        n = self._n_pixels
        out = {k: self._sums[k] / n for k in DEPTH_METRIC_NAMES}
        out["rmse"] = math.sqrt(out["rmse"])
        out["rmse_log"] = math.sqrt(out["rmse_log"])
        return out


@dataclass
class _Count:
    outliers: int = 0
    valid: int = 0
    epe_sum: float = 0.0

    def add(self, outlier: np.ndarray, mask: np.ndarray, err: Optional[np.ndarray]) -> None:
        self.valid += int(mask.sum())
        self.outliers += int((outlier & mask).sum())
        if err is not None:
            self.epe_sum += float(err[mask].sum())


def _pct(num: int, den: int) -> float:
    return 100.0 * num / den if den > 0 else math.nan


class SceneFlowMetricAccumulator:
    """Pooled KITTI 2015 scene-flow metrics (see the module docstring).

    ``compute()`` returns a flat dict. Outlier rates are in PERCENT: ``"D1-all"``, ``"D2-all"``,
    ``"Fl-all"``, ``"SF-all"``; with obj_map also ``"-bg"``/``"-fg"``; with noc maps ``"-noc"``
    (and ``"-noc-bg"``/``"-noc-fg"``). Pooled EPE in pixels: ``"D1-EPE"``, ``"D2-EPE"``, ``"Fl-EPE"``
    (the reference's ``f_epe``) and ``-noc`` versions. Valid pixel counts: ``"n-D1-all"`` etc.
    ``"num_images"``. When ``fx`` is passed to :meth:`update`, depth metrics of the KITTI split are
    added (GT depth = f_x·b/d_gt on disp_occ_0 pixels, prediction clamped to [min_depth, max_depth],
    per-image averaging) under the :data:`DEPTH_METRIC_NAMES` keys.

    A region (noc, bg/fg) is reported only if every image added provided the map it needs, so a
    pooled number never mixes images with and without it.
    """

    def __init__(
        self,
        baseline: float = KITTI_BASELINE_M,
        min_depth: float = MIN_DEPTH_M,
        max_depth: float = MAX_DEPTH_M,
        depth_pooling: str = "image",
    ) -> None:
        self.baseline = float(baseline)
        self.depth = DepthMetricAccumulator(min_depth, max_depth, pooling=depth_pooling, mask_gt_range=False)
        self.reset()

    def reset(self) -> None:
        self._counts: Dict[Tuple[str, str], _Count] = {}
        self._num_images = 0
        self._images_with_noc = 0
        self._images_with_obj = 0
        self._images_with_depth = 0
        self.depth.reset()

    def _count(self, metric: str, region: str) -> _Count:
        return self._counts.setdefault((metric, region), _Count())

    def update(
        self,
        pred_disp1,
        pred_disp2,
        pred_flow,
        gt_disp1,
        gt_disp1_valid,
        gt_disp2,
        gt_disp2_valid,
        gt_flow,
        gt_flow_valid,
        *,
        noc_disp1_valid=None,
        noc_disp2_valid=None,
        noc_flow_valid=None,
        obj_map=None,
        fx: Optional[float] = None,
    ) -> Dict[str, float]:
        """Add one image. Disparities (H, W) and flow (H, W, 2) are in pixels at GT resolution.

        ``*_valid`` are boolean GT masks (disp_occ_0, disp_occ_1, flow_occ); the ``noc_*`` masks are
        the valid masks of the ``*_noc`` maps (the GT values of the occ maps are used, the noc maps
        only select pixels -- the noc GT values are the same at those pixels). ``obj_map``: pixels
        with ``obj_map > 0`` are foreground. Returns this image's (unpooled) metrics.
        """
        d1p = _squeeze_map(pred_disp1, "pred_disp1")
        d2p = _squeeze_map(pred_disp2, "pred_disp2")
        flp = _flow_map(pred_flow, "pred_flow")
        d1g = _squeeze_map(gt_disp1, "gt_disp1")
        d2g = _squeeze_map(gt_disp2, "gt_disp2")
        flg = _flow_map(gt_flow, "gt_flow")
        shape = d1g.shape
        named = {
            "pred_disp1": d1p.shape,
            "pred_disp2": d2p.shape,
            "pred_flow": flp.shape[:2],
            "gt_disp2": d2g.shape,
            "gt_flow": flg.shape[:2],
        }
        masks = {
            "gt_disp1_valid": gt_disp1_valid,
            "gt_disp2_valid": gt_disp2_valid,
            "gt_flow_valid": gt_flow_valid,
            "noc_disp1_valid": noc_disp1_valid,
            "noc_disp2_valid": noc_disp2_valid,
            "noc_flow_valid": noc_flow_valid,
        }
        m = {k: (None if v is None else _squeeze_map(v, k, dtype=bool)) for k, v in masks.items()}
        obj = None if obj_map is None else _squeeze_map(obj_map, "obj_map", dtype=None)
        for k, v in m.items():
            if v is not None:
                named[k] = v.shape
        if obj is not None:
            named["obj_map"] = obj.shape
        bad = {k: s for k, s in named.items() if tuple(s) != shape}
        if bad:
            raise ValueError(f"all maps must have the GT shape {shape} of gt_disp1; mismatched: {bad}")

        v1, v2, vf = m["gt_disp1_valid"], m["gt_disp2_valid"], m["gt_flow_valid"]
        e1, o1 = disparity_outliers(d1p, d1g)
        e2, o2 = disparity_outliers(d2p, d2g)
        ef, of = flow_outliers(flp, flg)
        # Non-finite predictions (a diverged network) are outliers, never silently skipped.
        o1 |= ~np.isfinite(e1)
        o2 |= ~np.isfinite(e2)
        of |= ~np.isfinite(ef)
        vsf = v1 & v2 & vf
        osf = o1 | o2 | of

        per = {"D1": (o1, v1, e1), "D2": (o2, v2, e2), "Fl": (of, vf, ef), "SF": (osf, vsf, None)}
        regions: Dict[str, Dict[str, np.ndarray]] = {k: {"all": val[1]} for k, val in per.items()}
        has_noc = all(m[k] is not None for k in ("noc_disp1_valid", "noc_disp2_valid", "noc_flow_valid"))
        if has_noc:
            n1 = m["noc_disp1_valid"] & v1
            n2 = m["noc_disp2_valid"] & v2
            nf = m["noc_flow_valid"] & vf
            for k, nm in (("D1", n1), ("D2", n2), ("Fl", nf), ("SF", n1 & n2 & nf)):
                regions[k]["noc"] = nm
        if obj is not None:
            fg = obj > 0
            for k in per:
                for r in list(regions[k]):
                    base = regions[k][r]
                    prefix = "" if r == "all" else r + "-"
                    regions[k][prefix + "bg"] = base & ~fg
                    regions[k][prefix + "fg"] = base & fg

        image: Dict[str, float] = {}
        for k, (out, _, err) in per.items():
            for r, mask in regions[k].items():
                self._count(k, r).add(out, mask, err)
                n = int(mask.sum())
                image[f"{k}-{r}"] = _pct(int((out & mask).sum()), n)
                image[f"n-{k}-{r}"] = n
                if err is not None and r in ("all", "noc"):
                    image[f"{k}-EPE" + ("" if r == "all" else "-noc")] = float(err[mask].mean()) if n else math.nan

        self._num_images += 1
        self._images_with_noc += int(has_noc)
        self._images_with_obj += int(obj is not None)
        if fx is not None:
            self._images_with_depth += 1
            gt_depth = disparity_to_depth_np(d1g, fx, self.baseline)
            pred_depth = disparity_to_depth_np(d1p, fx, self.baseline)
            # A non-positive predicted disparity means "infinitely far": clamp to max depth.
            pred_depth[d1p <= 0] = self.depth.max_depth
            errs = self.depth.update(pred_depth, gt_depth, v1 & (d1g > 0))
            if errs is not None:
                image.update(errs)
        return image

    @property
    def num_images(self) -> int:
        return self._num_images

    def compute(self) -> Dict[str, float]:
        """Pooled metrics (see the class docstring)."""
        n = self._num_images
        keep_noc = n > 0 and self._images_with_noc == n
        keep_obj = n > 0 and self._images_with_obj == n
        out: Dict[str, float] = {}
        order = ["all", "bg", "fg", "noc", "noc-bg", "noc-fg"]
        for k in SCENE_FLOW_METRIC_NAMES:
            for r in order:
                if ("noc" in r and not keep_noc) or (r.endswith(("bg", "fg")) and not keep_obj):
                    continue
                c = self._counts.get((k, r))
                if c is None:
                    if r == "all":
                        out[f"{k}-all"] = math.nan
                        out[f"n-{k}-all"] = 0
                    continue
                out[f"{k}-{r}"] = _pct(c.outliers, c.valid)
                out[f"n-{k}-{r}"] = c.valid
        for k in ("D1", "D2", "Fl"):
            for r in ("all", "noc"):
                if r == "noc" and not keep_noc:
                    continue
                c = self._counts.get((k, r))
                key = f"{k}-EPE" + ("" if r == "all" else "-noc")
                out[key] = (c.epe_sum / c.valid) if c is not None and c.valid > 0 else math.nan
        if self._images_with_depth > 0:
            out.update(self.depth.compute())
        out["num_images"] = n
        return out


# ----------------------------------------------------------------------------------------------
# Eigen split: velodyne -> depth map (REFERENCE.md §7.3) and depth metrics
# ----------------------------------------------------------------------------------------------


def read_calib_txt(path: Union[str, Path]) -> Dict[str, np.ndarray]:
    """Parse a KITTI ``key: v1 v2 ...`` calibration file; non-numeric values (calib_time) are skipped."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    out: Dict[str, np.ndarray] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        numbers = []
        for token in value.split():
            try:
                numbers.append(float(token))
            except ValueError:
                numbers.append(None)
        if numbers and all(n is None for n in numbers):
            continue  # a text entry such as calib_time
        if any(n is None for n in numbers):
            raise ValueError(f"{path}, line {number}: expected numbers for {key.strip()!r}, got {value.strip()!r}")
        out[key.strip()] = np.array(numbers, dtype=np.float64)
    return out


def _calib(c, name: str) -> Mapping[str, np.ndarray]:
    if isinstance(c, (str, Path)):
        return read_calib_txt(c)
    if not isinstance(c, Mapping):
        raise TypeError(f"{name} must be a path or a dict of calibration arrays, got {type(c).__name__}")
    return c


def _get(calib: Mapping, key: str, size: int, name: str) -> np.ndarray:
    if key not in calib:
        raise KeyError(f"{name} has no {key!r} entry (keys: {sorted(calib)})")
    v = np.asarray(calib[key], dtype=np.float64).ravel()
    if v.size != size:
        raise ValueError(f"{name}[{key!r}] must have {size} values, got {v.size}")
    return v


def project_velodyne_to_depth(
    points,
    calib_velo_to_cam,
    calib_cam_to_cam,
    image_shape: Tuple[int, int],
    camera: int = 2,
) -> np.ndarray:
    """Sparse GT depth map (H, W) float32 from a velodyne scan, as godard_evaluation_kitti.py does.

    Args:
        points: (N, 4) or (N, 3) velodyne points (x forward, y left, z up; the 4th column,
            reflectance, is ignored).
        calib_velo_to_cam: path to calib_velo_to_cam.txt or a dict with ``R`` (9) and ``T`` (3).
        calib_cam_to_cam: path to calib_cam_to_cam.txt or a dict with ``R_rect_00`` (9) and
            ``P_rect_0{camera}`` (12).
        image_shape: (H, W) of the depth map.

    Points with x < 0 (behind the sensor) are dropped; the rest are projected with
    ``P_rect_0c · R_rect_00 · T_velo2cam``; pixel = round(u) - 1, round(v) - 1 (numpy's
    round-half-to-even, as the reference); points outside the image are dropped; depth = projected z;
    where several points fall on one pixel the LAST one in scan order wins; negative depths are 0.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    v2c = _calib(calib_velo_to_cam, "calib_velo_to_cam")
    c2c = _calib(calib_cam_to_cam, "calib_cam_to_cam")
    velo2cam = np.eye(4)
    velo2cam[:3, :3] = _get(v2c, "R", 9, "calib_velo_to_cam").reshape(3, 3)
    velo2cam[:3, 3] = _get(v2c, "T", 3, "calib_velo_to_cam")
    rect = np.eye(4)
    rect[:3, :3] = _get(c2c, "R_rect_00", 9, "calib_cam_to_cam").reshape(3, 3)
    p_rect = _get(c2c, f"P_rect_0{camera}", 12, "calib_cam_to_cam").reshape(3, 4)
    p_velo2im = p_rect @ rect @ velo2cam

    h, w = int(image_shape[0]), int(image_shape[1])
    pts = pts[pts[:, 0] >= 0]
    hom = np.concatenate([pts[:, :3], np.ones((pts.shape[0], 1))], axis=1)
    im = hom @ p_velo2im.T  # (N, 3)
    z = im[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(im[:, 0] / z) - 1
        v = np.round(im[:, 1] / z) - 1
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, z = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok]
    depth = np.zeros((h, w), dtype=np.float64)
    lin = v * w + u
    # Last write wins, made explicit (numpy does not promise an order for repeated fancy indices).
    rev_unique, rev_first = np.unique(lin[::-1], return_index=True)
    last = lin.size - 1 - rev_first
    depth.flat[rev_unique] = z[last]
    depth[depth < 0] = 0
    return depth.astype(np.float32)


def eigen_depth_metrics(
    pred_depths: Iterable,
    gt_depths: Iterable,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    pooling: str = "image",
) -> Dict[str, float]:
    """Eigen-split depth metrics from predicted and GT depth maps (pairs of equal shape).

    GT maps are arrays (the ``projected_depth/*.npy`` of Self-Mono-SF, or the output of
    :func:`project_velodyne_to_depth`) or paths to ``.npy`` files. GT is masked to
    ``min_depth < g < max_depth``, predictions clamped to [min_depth, max_depth]; no Garg crop and
    no median scaling (REFERENCE.md §7.3). Per-image means averaged over images by default.
    Returns the :data:`DEPTH_METRIC_NAMES` keys plus ``num_images``.
    """
    acc = DepthMetricAccumulator(min_depth, max_depth, pooling=pooling, mask_gt_range=True)
    for i, (p, g) in enumerate(zip(pred_depths, gt_depths)):
        if isinstance(g, (str, Path)):
            g = np.load(g)
        p = _squeeze_map(p, f"pred_depths[{i}]")
        g = _squeeze_map(g, f"gt_depths[{i}]")
        if p.shape != g.shape:
            raise ValueError(f"pred_depths[{i}] has shape {p.shape}, gt_depths[{i}] {g.shape}: resize the prediction first")
        acc.update(p, g)
    out = acc.compute()
    out["num_images"] = acc.num_images
    return out
