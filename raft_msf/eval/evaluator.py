"""KITTI Scene Flow 2015 and Eigen-split evaluation (REFERENCE.md §7).

Protocol of :func:`evaluate_kitti2015` (§7.1, Self-Mono-SF / RAFT-MSF ``Eval_SceneFlow_KITTI_Train``):

1. every pair, no crop, resized to ``size`` = 256×832 (bilinear, align_corners=True), K scaled by
   (832/W, 256/H);
2. the network runs both directions (``forward_bidirectional``; only the forward result is scored,
   so ``bidirectional=False`` gives the same numbers with half the passes), the LAST iteration is
   used;
3. flip post-processing (§7.4): the same passes on the horizontally flipped images with
   :func:`raft_msf.geometry.flip_intrinsics` (``flip_convention``: c_x -> W - 1 - c_x, or W - c_x as
   the release's ``input_k_l1_flip_aug``), flipped back (scene-flow x negated) and blended with
   :func:`raft_msf.inference.flip_postprocess`;
4. disparity (width fraction) and scene flow are upsampled to the GT size (bilinear,
   align_corners=True); disparity × W_gt gives pixels; scene flow is metric and not rescaled;
5. with the ORIGINAL K: depth Z = clamp(f_x·0.54/d, 1e-3, 80), optical flow
   F = π(K(Z·K⁻¹p̃ + s)) − p, D2 disparity = f_x·0.54/(Z + s_z);
6. D1/D2/Fl/SF outliers pooled over all valid pixels of the dataset, plus KITTI-split depth
   metrics (per-image averaged) -- see :mod:`raft_msf.eval.metrics`.

:func:`evaluate_predictions` scores KITTI-format result folders with the same metric code,
:func:`evaluate_constant_baseline` a constant-disparity / zero-motion predictor, and
:func:`evaluate_eigen` monocular depth on the Eigen test split (§7.3).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
import warnings
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry import (
    KITTI_BASELINE_M,
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    disp_after_scene_flow,
    disp_to_depth,
    FlipConvention,
    check_flip_convention,
    flip_intrinsics,
    scale_intrinsics,
    scene_flow_to_optical_flow,
)
from ..inference import flip_back
from ..inference import flip_postprocess as blend_flipped
from ..io_utils import atomic_write_text
from ..model import RAFTMSF
from ..model.frozen import as_inference_model
from .error_maps import disparity_error_image, flow_error_image, save_error_image, scene_flow_error_image
from .metrics import (
    DEPTH_METRIC_NAMES,
    SCENE_FLOW_METRIC_NAMES,
    DepthMetricAccumulator,
    SceneFlowMetricAccumulator,
    project_velodyne_to_depth,
    read_calib_txt,
)

__all__ = [
    "EVAL_SIZE",
    "predict_scene_flow",
    "upsample_to_gt",
    "predict_kitti_outputs",
    "ConstantSceneFlowModel",
    "mean_gt_disparity_fraction",
    "evaluate_kitti2015",
    "evaluate_predictions",
    "evaluate_constant_baseline",
    "evaluate_eigen",
    "format_table",
    "write_results_json",
]

PathLike = Union[str, Path]

#: Network input size of the evaluation protocol (H, W).
EVAL_SIZE = (256, 832)


# ----------------------------------------------------------------------------------------------
# prediction
# ----------------------------------------------------------------------------------------------


def _last(output, attr: str) -> Tensor:
    seq = getattr(output, attr)
    return seq[-1] if isinstance(seq, (list, tuple)) else seq


def _run(model, img1: Tensor, img2: Tensor, K: Tensor, iters: Optional[int], bidirectional: bool) -> Tuple[Tensor, Tensor]:
    kwargs = {} if iters is None else {"iters": int(iters)}
    if isinstance(model, RAFTMSF):
        kwargs["final_only"] = True  # only the last estimate is scored
    if bidirectional and hasattr(model, "forward_bidirectional"):
        out, _ = model.forward_bidirectional(img1, img2, K, **kwargs)
    else:
        out = model(img1, img2, K, **kwargs)
    return _last(out, "disp"), _last(out, "sf")


def predict_scene_flow(
    model,
    image1: Tensor,
    image2: Tensor,
    K: Tensor,
    *,
    size: Optional[Sequence[int]] = EVAL_SIZE,
    iters: Optional[int] = None,
    flip_postprocess: bool = True,
    bidirectional: bool = True,
    flip_convention: FlipConvention = "pixel",
) -> Tuple[Tensor, Tensor]:
    """Disparity (B, 1, h, w) width fraction and scene flow (B, 3, h, w) m at network resolution.

    ``image1``/``image2`` are float (B, 3, H, W) in [0, 1] (or uint8, divided by 255) at the original
    size, ``K`` (B, 3, 3) or (3, 3) their intrinsics. Steps 1–3 of the module docstring; ``size=None``
    runs at the input size; ``flip_convention`` as :func:`raft_msf.geometry.flip_intrinsics`. Runs under
    ``torch.inference_mode``; the caller sets ``model.eval()``.
    """
    check_flip_convention(flip_convention)
    if image1.dtype == torch.uint8:
        image1 = image1.float() / 255.0
        image2 = image2.float() / 255.0
    if image1.dim() == 3:
        image1, image2 = image1.unsqueeze(0), image2.unsqueeze(0)
    K = K.to(device=image1.device, dtype=torch.float32)
    if K.dim() == 2:
        K = K.unsqueeze(0).expand(image1.shape[0], 3, 3)
    h0, w0 = image1.shape[-2:]
    with torch.inference_mode():
        if size is not None and (int(size[0]), int(size[1])) != (h0, w0):
            h, w = int(size[0]), int(size[1])
            image1 = F.interpolate(image1, size=(h, w), mode="bilinear", align_corners=True)
            image2 = F.interpolate(image2, size=(h, w), mode="bilinear", align_corners=True)
            K = scale_intrinsics(K, w / w0, h / h0)
        disp, sf = _run(model, image1, image2, K, iters, bidirectional)
        if flip_postprocess:
            w = image1.shape[-1]
            disp_f, sf_f = _run(
                model, image1.flip(-1), image2.flip(-1), flip_intrinsics(K, w, flip_convention), iters, bidirectional
            )
            disp_r, sf_r = flip_back(disp_f, sf_f)
            disp = blend_flipped(disp, disp_r)
            sf = blend_flipped(sf, sf_r)
    return disp.float(), sf.float()


def upsample_to_gt(
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    gt_size: Sequence[int],
    baseline: float = KITTI_BASELINE_M,
) -> Dict[str, np.ndarray]:
    """Steps 4–5: maps at GT resolution from network-resolution disparity and scene flow.

    ``K`` is the ORIGINAL (GT-resolution) intrinsics. Returns numpy float32 arrays for the first
    batch element: ``disp1`` (H, W) px, ``disp2`` (H, W) px (D2), ``flow`` (H, W, 2) px,
    ``depth`` (H, W) m (clamped), ``sf`` (H, W, 3) m.
    """
    h, w = int(gt_size[0]), int(gt_size[1])
    K = K.to(device=disp.device, dtype=torch.float32)
    if K.dim() == 2:
        K = K.unsqueeze(0)
    with torch.inference_mode():
        disp_up = F.interpolate(disp[:1].float(), size=(h, w), mode="bilinear", align_corners=True)
        sf_up = F.interpolate(sf[:1].float(), size=(h, w), mode="bilinear", align_corners=True)
        flow = scene_flow_to_optical_flow(disp_up, sf_up, K[:1], baseline)
        disp2, depth = disp_after_scene_flow(disp_up, sf_up, K[:1], baseline)
    return {
        "disp1": (disp_up[0, 0] * w).cpu().numpy(),
        "disp2": disp2[0, 0].cpu().numpy(),
        "flow": flow[0].permute(1, 2, 0).cpu().numpy(),
        "depth": depth[0, 0].cpu().numpy(),
        "sf": sf_up[0].permute(1, 2, 0).cpu().numpy(),
    }


def predict_kitti_outputs(
    model,
    sample,
    *,
    size: Optional[Sequence[int]] = EVAL_SIZE,
    iters: Optional[int] = None,
    flip_postprocess: bool = True,
    bidirectional: bool = True,
    device: Union[str, torch.device] = "cpu",
    baseline: float = KITTI_BASELINE_M,
    flip_convention: FlipConvention = "pixel",
) -> Dict[str, np.ndarray]:
    """The full KITTI 2015 protocol for one :class:`~raft_msf.data.kitti2015.Kitti2015Sample`."""
    img1, img2 = (t.to(device) for t in sample.images_float())
    disp, sf = predict_scene_flow(
        model, img1, img2, sample.K.unsqueeze(0).to(device),
        size=size, iters=iters, flip_postprocess=flip_postprocess, bidirectional=bidirectional,
        flip_convention=flip_convention,
    )
    return upsample_to_gt(disp, sf, sample.K.unsqueeze(0).to(device), (sample.height, sample.width), baseline)


# ----------------------------------------------------------------------------------------------
# trivial baseline
# ----------------------------------------------------------------------------------------------


class ConstantSceneFlowModel(nn.Module):
    """A "model" predicting a constant disparity fraction and zero scene flow (hence zero optical flow).

    Has the :class:`raft_msf.model.RAFTMSF` call interface (``forward(img1, img2, K)`` and
    ``forward_bidirectional``), so every evaluator accepts it. Disparity in pixels =
    ``disp_fraction`` × image width; D2 = D1 (no motion).
    """

    def __init__(self, disp_fraction: float) -> None:
        super().__init__()
        if not (disp_fraction > 0 and math.isfinite(disp_fraction)):
            raise ValueError(f"disp_fraction must be a positive width fraction, got {disp_fraction}")
        self.disp_fraction = float(disp_fraction)

    def forward(self, img1: Tensor, img2: Tensor, K: Tensor, *, iters: Optional[int] = None):
        from ..model import SceneFlowOutput

        b, _, h, w = img1.shape
        disp = img1.new_full((b, 1, h, w), self.disp_fraction)
        zeros = img1.new_zeros((b, 3, h, w))
        return SceneFlowOutput(disp=[disp], sf=[zeros], flow=[zeros[:, :2]])

    def forward_bidirectional(self, img1: Tensor, img2: Tensor, K: Tensor, K2=None, *, iters=None):
        return self(img1, img2, K), self(img2, img1, K if K2 is None else K2)

    def extra_repr(self) -> str:
        return f"disp_fraction={self.disp_fraction}"


def mean_gt_disparity_fraction(dataset) -> float:
    """Pooled mean of d_gt / W over the valid disp_occ_0 pixels of the dataset."""
    total, count = 0.0, 0
    for sample in dataset:
        d, v = sample.gt["disp_occ_0"], sample.gt_valid["disp_occ_0"]
        total += float(d[v].astype(np.float64).sum()) / sample.width
        count += int(v.sum())
    if count == 0:
        raise ValueError("the dataset has no valid disp_occ_0 pixel")
    return total / count


# ----------------------------------------------------------------------------------------------
# output helpers
# ----------------------------------------------------------------------------------------------


def _json_safe(x):
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, Path):
        return str(x)
    return x


def write_results_json(path: PathLike, results: Mapping[str, Any]) -> Path:
    """Write results as JSON atomically (NaN -> null)."""
    return atomic_write_text(path, json.dumps(_json_safe(results), indent=2, sort_keys=False) + "\n")


_CSV_FIRST = ("name", "image", "D1-all", "D2-all", "Fl-all", "SF-all", "D1-EPE", "D2-EPE", "Fl-EPE") + DEPTH_METRIC_NAMES


def _write_csv(path: PathLike, rows: List[Dict[str, Any]]) -> Path:
    columns: List[str] = [k for k in _CSV_FIRST if any(k in row for row in rows)]
    for row in rows:
        for k in row:
            if k not in columns:
                columns.append(k)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()})
    return atomic_write_text(path, buf.getvalue())


def _fmt(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}"


def format_table(results: Mapping[str, Any]) -> str:
    """A plain-text table of a results dict (the one returned by the evaluators, or its ``metrics``)."""
    m = results.get("metrics", results)
    title = results.get("title") or results.get("dataset", "results")
    lines = [f"{title}: {m.get('num_images', '?')} images"]
    if any(f"{k}-all" in m for k in SCENE_FLOW_METRIC_NAMES):
        regions = [r for r in ("all", "bg", "fg", "noc", "noc-bg", "noc-fg") if f"D1-{r}" in m]
        lines.append("outliers (%)  " + "".join(f"{r:>9}" for r in regions))
        for k in SCENE_FLOW_METRIC_NAMES:
            lines.append(f"{k:<14}" + "".join(f"{_fmt(m.get(f'{k}-{r}')):>9}" for r in regions))
        epes = [(k, m.get(f"{k}-EPE")) for k in ("D1", "D2", "Fl") if f"{k}-EPE" in m]
        if epes:
            lines.append("EPE (px)      " + "".join(f"{k}: {_fmt(v, 3):<9}" for k, v in epes))
    if any(k in m for k in DEPTH_METRIC_NAMES):
        lines.append("depth         " + "".join(f"{k:>10}" for k in DEPTH_METRIC_NAMES))
        lines.append(" " * 14 + "".join(f"{_fmt(m.get(k), 4):>10}" for k in DEPTH_METRIC_NAMES))
    return "\n".join(lines)


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="pair", dynamic_ncols=True)


def _error_maps(out_dir: Path, name: str, pred: Mapping[str, np.ndarray], sample) -> List[str]:
    gt, gv = sample.gt, sample.gt_valid
    noc = gv.get
    pictures = {
        f"{name}_d1_error.png": disparity_error_image(pred["disp1"], gt["disp_occ_0"], gv["disp_occ_0"], noc("disp_noc_0")),
        f"{name}_d2_error.png": disparity_error_image(pred["disp2"], gt["disp_occ_1"], gv["disp_occ_1"], noc("disp_noc_1")),
        f"{name}_fl_error.png": flow_error_image(pred["flow"], gt["flow_occ"], gv["flow_occ"], noc("flow_noc")),
        f"{name}_sf_error.png": scene_flow_error_image(
            pred["disp1"], pred["disp2"], pred["flow"],
            gt["disp_occ_0"], gv["disp_occ_0"], gt["disp_occ_1"], gv["disp_occ_1"], gt["flow_occ"], gv["flow_occ"],
            noc("flow_noc"),
        ),
    }
    for fname, rgb in pictures.items():
        save_error_image(out_dir / fname, rgb)
    return [str(out_dir / f) for f in pictures]


def _update(acc: SceneFlowMetricAccumulator, pred: Mapping[str, np.ndarray], sample) -> Dict[str, float]:
    gt, gv = sample.gt, sample.gt_valid
    return acc.update(
        pred["disp1"], pred["disp2"], pred["flow"],
        gt["disp_occ_0"], gv["disp_occ_0"], gt["disp_occ_1"], gv["disp_occ_1"], gt["flow_occ"], gv["flow_occ"],
        noc_disp1_valid=gv.get("disp_noc_0"), noc_disp2_valid=gv.get("disp_noc_1"), noc_flow_valid=gv.get("flow_noc"),
        obj_map=sample.obj_map, fx=_focal_length(sample),
    )


def _focal_length(sample) -> Optional[float]:
    """f_x of the sample, or None when its intrinsics are unknown (NaN K): then no depth metrics."""
    fx = float(sample.K[0, 0])
    return fx if math.isfinite(fx) else None


def _score_loop(
    dataset,
    predict,
    *,
    title: str,
    progress: bool,
    per_image_csv: Optional[PathLike],
    error_map_dir: Optional[PathLike],
    error_map_indices: Iterable,
    baseline: float,
) -> Tuple[Dict[str, float], List[Dict[str, Any]], List[str]]:
    if not getattr(dataset, "load_gt", True) or getattr(dataset, "split", "training") != "training":
        raise ValueError("evaluation needs the KITTI 2015 training split with ground truth (load_gt=True)")
    acc = SceneFlowMetricAccumulator(baseline=baseline)
    rows: List[Dict[str, Any]] = []
    maps: List[str] = []
    wanted = {int(i) for i in error_map_indices}
    bar = _progress(range(len(dataset)), len(dataset), title, progress)
    for i in bar:
        sample = dataset[i]
        pred = predict(sample)
        per = _update(acc, pred, sample)
        rows.append({"name": sample.name, **per})
        if error_map_dir is not None and int(sample.name) in wanted:
            maps += _error_maps(Path(error_map_dir), sample.name, pred, sample)
        if progress and hasattr(bar, "set_postfix"):
            running = acc.compute()
            bar.set_postfix(D1=_fmt(running["D1-all"]), SF=_fmt(running["SF-all"]), refresh=False)
    metrics = acc.compute()
    if per_image_csv is not None:
        _write_csv(per_image_csv, rows)
    return metrics, rows, maps


def _finish(results: Dict[str, Any], json_path: Optional[PathLike], print_table: bool) -> Dict[str, Any]:
    if json_path is not None:
        write_results_json(json_path, results)
    if print_table:
        print(format_table(results))
    return results


# ----------------------------------------------------------------------------------------------
# entry points
# ----------------------------------------------------------------------------------------------


def evaluate_kitti2015(
    model,
    dataset,
    *,
    size: Optional[Sequence[int]] = EVAL_SIZE,
    iters: Optional[int] = None,
    flip_postprocess: bool = True,
    bidirectional: bool = True,
    device: Union[str, torch.device] = "cpu",
    progress: bool = True,
    json_path: Optional[PathLike] = None,
    per_image_csv: Optional[PathLike] = None,
    error_map_dir: Optional[PathLike] = None,
    error_map_indices: Iterable = (),
    print_table: bool = False,
    baseline: float = KITTI_BASELINE_M,
    flip_convention: FlipConvention = "pixel",
) -> Dict[str, Any]:
    """Evaluate a scene-flow model on KITTI 2015 training with the protocol of the module docstring.

    Args:
        model: a :class:`raft_msf.model.RAFTMSF` (or anything with its call interface); moved to
            ``device`` and put in eval mode for the run (its train/eval mode is restored after).
        dataset: a :class:`raft_msf.data.kitti2015.Kitti2015Dataset` (training split with GT), or a
            root folder to open one.
        size: network input (H, W); None = original size (must be a multiple of 8).
        iters: recurrent iterations (None: the model's default, 10 for RAFT-MSF).
        flip_postprocess: §7.4 flip post-processing (doubles the passes).
        flip_convention: principal point of the flipped images, ``"pixel"`` (W - 1 - c_x) or
            ``"release"`` (W - c_x); :func:`raft_msf.geometry.flip_intrinsics`.
        bidirectional: run both directions as the reference does (same numbers, twice the passes).
        json_path, per_image_csv: optional outputs (written atomically).
        error_map_dir, error_map_indices: KITTI log-colour error maps for these frame ids.
        print_table: print :func:`format_table` at the end.

    Returns:
        ``{"dataset", "title", "num_images", "protocol", "metrics", "seconds", "outputs"}``;
        ``metrics`` as :meth:`SceneFlowMetricAccumulator.compute` (outliers in %).
    """
    check_flip_convention(flip_convention)
    if isinstance(dataset, (str, Path)):
        from ..data.kitti2015 import Kitti2015Dataset

        dataset = Kitti2015Dataset(dataset, "training")
    was_training = getattr(model, "training", False)
    if isinstance(model, nn.Module):
        model.to(device).eval()
    start = time.perf_counter()
    try:
        # a fresh snapshot of the model as it is now, packed for the network size (both directions in one batch)
        net = as_inference_model(model, size, 2 if bidirectional else 1)
        metrics, _, maps = _score_loop(
            dataset,
            lambda s: predict_kitti_outputs(
                net, s, size=size, iters=iters, flip_postprocess=flip_postprocess,
                bidirectional=bidirectional, device=device, baseline=baseline, flip_convention=flip_convention,
            ),
            title="KITTI 2015",
            progress=progress,
            per_image_csv=per_image_csv,
            error_map_dir=error_map_dir,
            error_map_indices=error_map_indices,
            baseline=baseline,
        )
    finally:
        if isinstance(model, nn.Module) and was_training:
            model.train()
    seconds = time.perf_counter() - start
    results = {
        "dataset": "kitti2015",
        "title": f"KITTI 2015 {getattr(dataset, 'split', 'training')}",
        "root": str(getattr(dataset, "dir", "")),
        "num_images": len(dataset),
        "protocol": {
            "size": None if size is None else [int(size[0]), int(size[1])],
            "iters": iters if iters is not None else getattr(model, "iters", None),
            "flip_postprocess": bool(flip_postprocess),
            "flip_convention": flip_convention,
            "bidirectional": bool(bidirectional),
            "baseline_m": baseline,
            "outlier_pooling": "pixels pooled over the dataset",
            "depth_pooling": "per-image mean, averaged over images",
        },
        "metrics": metrics,
        "seconds": seconds,
        "outputs": {"json": json_path, "per_image_csv": per_image_csv, "error_maps": maps},
    }
    return _finish(results, json_path, print_table)


def evaluate_constant_baseline(
    dataset,
    disp_fraction: Optional[float] = None,
    **kwargs,
) -> Dict[str, Any]:
    """Score the constant-disparity, zero-scene-flow predictor with the same protocol and metrics.

    ``disp_fraction`` is the disparity as a fraction of the image width (pixels = fraction × W);
    None uses :func:`mean_gt_disparity_fraction` of the dataset (an oracle constant, the strongest
    constant). Keyword arguments go to :func:`evaluate_kitti2015` (flip post-processing is a no-op
    for a constant and is switched off unless asked for).
    """
    if isinstance(dataset, (str, Path)):
        from ..data.kitti2015 import Kitti2015Dataset

        dataset = Kitti2015Dataset(dataset, "training")
    if disp_fraction is None:
        disp_fraction = mean_gt_disparity_fraction(dataset)
    kwargs.setdefault("flip_postprocess", False)
    kwargs.setdefault("bidirectional", False)
    results = evaluate_kitti2015(ConstantSceneFlowModel(disp_fraction), dataset, **kwargs)
    results["title"] = f"constant baseline (disp = {disp_fraction:.4f} W, sf = 0)"
    results["protocol"]["disp_fraction"] = disp_fraction
    if kwargs.get("json_path") is not None:
        write_results_json(kwargs["json_path"], results)
    return results


PREDICTION_FOLDERS = ("disp_0", "disp_1", "flow")


def _predictions_dataset(gt_root: PathLike, indices: Optional[Sequence[int]]):
    """The KITTI 2015 training ground truth for scoring result files. D1, D2, Fl and SF need no
    intrinsics, so a frame with neither a ``calib_cam_to_cam/<frame>.txt`` nor a known KITTI image
    width gets a NaN K (no depth metrics) instead of an error; a malformed calibration file still
    raises."""
    from ..data.kitti2015 import Kitti2015Dataset, Kitti2015Error

    class _ScoringDataset(Kitti2015Dataset):
        def intrinsics_for(self, name: str, width: int) -> np.ndarray:
            if (self.dir / "calib_cam_to_cam" / f"{name}.txt").is_file():
                return super().intrinsics_for(name, width)
            try:
                return super().intrinsics_for(name, width)
            except Kitti2015Error:
                return np.full((3, 3), np.nan)

    return _ScoringDataset(gt_root, "training", indices)


def evaluate_predictions(
    pred_dir: PathLike,
    gt_root: PathLike,
    *,
    indices: Optional[Sequence[int]] = None,
    progress: bool = True,
    json_path: Optional[PathLike] = None,
    per_image_csv: Optional[PathLike] = None,
    error_map_dir: Optional[PathLike] = None,
    error_map_indices: Iterable = (),
    print_table: bool = False,
    baseline: float = KITTI_BASELINE_M,
) -> Dict[str, Any]:
    """Score a folder of KITTI-format results (``disp_0/``, ``disp_1/``, ``flow/`` with ``XXXXXX_10.png``).

    The files are read with the KITTI codecs and scored against the training GT under ``gt_root``
    with the same metric code as :func:`evaluate_kitti2015`. Every expected file must exist: a
    FileNotFoundError lists the missing ones. Predictions must be at GT resolution. Predicted
    pixels marked invalid (disparity 0, flow valid bit 0) are scored as they decode (0) -- the
    official devkit would interpolate them; the count is reported as ``invalid_prediction_pixels``.
    """
    from ..data.kitti_png import read_disparity_png, read_flow_png

    pred_dir = Path(pred_dir)
    dataset = _predictions_dataset(gt_root, indices)
    missing = [
        str(pred_dir / folder / f"{name}_10.png")
        for folder in PREDICTION_FOLDERS
        for name in dataset.names
        if not (pred_dir / folder / f"{name}_10.png").is_file()
    ]
    if missing:
        shown = "\n  ".join(missing[:20])
        more = f"\n  ... and {len(missing) - 20} more" if len(missing) > 20 else ""
        raise FileNotFoundError(
            f"{len(missing)} prediction file(s) missing under {pred_dir} "
            f"(expected {', '.join(f + '/XXXXXX_10.png' for f in PREDICTION_FOLDERS)} for {len(dataset)} frames):"
            f"\n  {shown}{more}"
        )
    invalid = {"count": 0}
    no_intrinsics: List[str] = []

    def read(sample) -> Dict[str, np.ndarray]:
        if _focal_length(sample) is None:
            no_intrinsics.append(sample.name)
        d1, v1 = read_disparity_png(pred_dir / "disp_0" / f"{sample.name}_10.png")
        d2, v2 = read_disparity_png(pred_dir / "disp_1" / f"{sample.name}_10.png")
        fl, vf = read_flow_png(pred_dir / "flow" / f"{sample.name}_10.png")
        for what, arr in (("disp_0", d1), ("disp_1", d2), ("flow", fl)):
            if arr.shape[:2] != (sample.height, sample.width):
                raise ValueError(
                    f"{pred_dir / what / (sample.name + '_10.png')}: size {arr.shape[1]}x{arr.shape[0]} does not "
                    f"match the ground truth {sample.width}x{sample.height}"
                )
        invalid["count"] += int((~v1).sum() + (~v2).sum() + (~vf).sum())
        return {"disp1": d1, "disp2": d2, "flow": fl}

    start = time.perf_counter()
    metrics, _, maps = _score_loop(
        dataset, read, title="KITTI 2015 predictions", progress=progress, per_image_csv=per_image_csv,
        error_map_dir=error_map_dir, error_map_indices=error_map_indices, baseline=baseline,
    )
    if invalid["count"]:
        warnings.warn(
            f"{invalid['count']} predicted pixels are marked invalid in {pred_dir}; they are scored as 0 "
            "(the official devkit interpolates them)",
            stacklevel=2,
        )
    if no_intrinsics:
        warnings.warn(
            f"depth metrics skipped for {len(no_intrinsics)} of {len(dataset)} frames (e.g. {no_intrinsics[0]}): no "
            f"calib_cam_to_cam/<frame>.txt under {dataset.dir} and no KITTI 2015 intrinsics for their image width; "
            "D1, D2, Fl and SF need none",
            stacklevel=2,
        )
    results = {
        "dataset": "kitti2015",
        "title": f"KITTI 2015 predictions {pred_dir}",
        "root": str(dataset.dir),
        "predictions": str(pred_dir),
        "num_images": len(dataset),
        "invalid_prediction_pixels": invalid["count"],
        "frames_without_intrinsics": no_intrinsics,
        "metrics": metrics,
        "seconds": time.perf_counter() - start,
        "outputs": {"json": json_path, "per_image_csv": per_image_csv, "error_maps": maps},
    }
    return _finish(results, json_path, print_table)


# ----------------------------------------------------------------------------------------------
# Eigen split
# ----------------------------------------------------------------------------------------------


def _read_split(split_file) -> List[str]:
    if isinstance(split_file, (str, Path)):
        path = Path(split_file)
        if not path.is_file():
            raise FileNotFoundError(f"Eigen split file not found: {path}")
        lines = path.read_text().splitlines()
    else:
        lines = list(split_file)
    return [ln.strip().split()[0] for ln in lines if ln.strip()]


def _find_image(path: Path) -> Optional[Path]:
    if path.is_file():
        return path
    for ext in (".png", ".jpg", ".jpeg"):
        alt = path.with_suffix(ext)
        if alt.is_file():
            return alt
    return None


def _eigen_intrinsics(root: Path, date: str) -> np.ndarray:
    from ..data.calibration import KITTI_RAW_INTRINSICS_BY_DATE, intrinsics_from_calib, read_calib_cam_to_cam

    calib = root / date / "calib_cam_to_cam.txt"
    if calib.is_file():
        return intrinsics_from_calib(read_calib_cam_to_cam(calib), camera=2)
    if date in KITTI_RAW_INTRINSICS_BY_DATE:
        return KITTI_RAW_INTRINSICS_BY_DATE[date].copy()
    raise FileNotFoundError(f"no calibration for date {date!r}: {calib} is missing and the date is not a KITTI raw date")


def _eigen_gt(root: Path, rel: str, image_shape: Tuple[int, int], gt: str) -> np.ndarray:
    rel_path = Path(rel)
    npy = root / Path(str(rel_path.with_suffix(".npy")).replace("image_02", "projected_depth"))
    if gt in ("auto", "npy") and npy.is_file():
        depth = np.load(npy)
        return np.asarray(depth, np.float64).squeeze()
    parts = rel_path.parts  # date / drive / image_02 / data / frame.ext
    velo = root / parts[0] / parts[1] / "velodyne_points" / "data" / (rel_path.stem + ".bin")
    if gt in ("auto", "velodyne") and velo.is_file():
        points = np.fromfile(velo, dtype=np.float32).reshape(-1, 4)
        date_dir = root / parts[0]
        return project_velodyne_to_depth(
            points, date_dir / "calib_velo_to_cam.txt", read_calib_txt(date_dir / "calib_cam_to_cam.txt"), image_shape
        ).astype(np.float64)
    raise FileNotFoundError(f"no Eigen ground truth for {rel}: neither {npy} nor {velo} exists (gt={gt!r})")


def evaluate_eigen(
    model,
    root: PathLike,
    split_file,
    *,
    size: Optional[Sequence[int]] = EVAL_SIZE,
    iters: Optional[int] = None,
    flip_postprocess: bool = True,
    device: Union[str, torch.device] = "cpu",
    progress: bool = True,
    json_path: Optional[PathLike] = None,
    per_image_csv: Optional[PathLike] = None,
    gt: str = "auto",
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    pooling: str = "image",
    print_table: bool = False,
    baseline: float = KITTI_BASELINE_M,
    flip_convention: FlipConvention = "pixel",
) -> Dict[str, Any]:
    """Monocular depth on the Eigen test split (REFERENCE.md §7.3).

    Args:
        root: KITTI raw root (the folder with the date folders).
        split_file: the Eigen test list (``eigen_test.txt``: ``<date>/<drive>/image_02/data/<id>.jpg``
            per line) or a list of such relative paths. png/jpg are both accepted.
        gt: ``"npy"`` (``projected_depth/.../<id>.npy`` of Self-Mono-SF), ``"velodyne"``
            (``velodyne_points/data/<id>.bin`` projected with :func:`project_velodyne_to_depth`) or
            ``"auto"`` (npy when present, else velodyne).
        Others: as :func:`evaluate_kitti2015`; ``pooling`` as :class:`DepthMetricAccumulator`.

    Depth comes from the left image's disparity only; the network's second frame is id + 1 (id − 1
    when id + 1 does not exist). Prediction upsampled to GT size, × W, depth clamped to
    [min_depth, max_depth]; GT masked to (min_depth, max_depth); no crop, no median scaling.
    """
    from ..data.kitti_png import read_image

    check_flip_convention(flip_convention)
    root = Path(root)
    entries = _read_split(split_file)
    if not entries:
        raise ValueError("the Eigen split is empty")
    was_training = getattr(model, "training", False)
    if isinstance(model, nn.Module):
        model.to(device).eval()
    acc = DepthMetricAccumulator(min_depth, max_depth, pooling=pooling, mask_gt_range=True)
    rows: List[Dict[str, Any]] = []
    start = time.perf_counter()
    try:
        net = as_inference_model(model, size)  # a fresh snapshot of the model as it is now
        for rel in _progress(entries, len(entries), "Eigen", progress):
            p1 = _find_image(root / rel)
            if p1 is None:
                raise FileNotFoundError(f"Eigen test image not found: {root / rel}")
            stem, width_digits = p1.stem, len(p1.stem)
            nxt = _find_image(p1.with_name(f"{int(stem) + 1:0{width_digits}d}{p1.suffix}"))
            if nxt is None and int(stem) > 0:
                nxt = _find_image(p1.with_name(f"{int(stem) - 1:0{width_digits}d}{p1.suffix}"))
            if nxt is None:
                raise FileNotFoundError(f"no neighbouring frame (id+1 or id-1) for {p1}")
            img1 = torch.from_numpy(read_image(p1)).permute(2, 0, 1)[None].float().div_(255.0).to(device)
            img2 = torch.from_numpy(read_image(nxt)).permute(2, 0, 1)[None].float().div_(255.0).to(device)
            K = torch.from_numpy(_eigen_intrinsics(root, Path(rel).parts[0]).astype(np.float32))[None].to(device)
            h, w = img1.shape[-2:]
            gt_depth = _eigen_gt(root, rel, (h, w), gt)
            disp, _ = predict_scene_flow(
                net, img1, img2, K, size=size, iters=iters, flip_postprocess=flip_postprocess, bidirectional=False,
                flip_convention=flip_convention,
            )
            gh, gw = gt_depth.shape
            if (gh, gw) != (h, w):
                # GT at another size than the image: scale K to it (disparity is a width fraction).
                K = scale_intrinsics(K, gw / w, gh / h)
            with torch.inference_mode():
                disp_up = F.interpolate(disp, size=(gh, gw), mode="bilinear", align_corners=True)
                pred_depth = disp_to_depth(disp_up, K, baseline, min_depth, max_depth)[0, 0].cpu().numpy()
            errs = acc.update(pred_depth, gt_depth)
            rows.append({"image": rel, **(errs or {})})
    finally:
        if isinstance(model, nn.Module) and was_training:
            model.train()
    metrics = acc.compute()
    metrics["num_images"] = acc.num_images
    metrics["num_skipped"] = acc.num_skipped
    if per_image_csv is not None:
        _write_csv(per_image_csv, rows)
    results = {
        "dataset": "eigen",
        "title": "Eigen test split (depth)",
        "root": str(root),
        "num_images": len(entries),
        "protocol": {
            "size": None if size is None else [int(size[0]), int(size[1])],
            "iters": iters if iters is not None else getattr(model, "iters", None),
            "flip_postprocess": bool(flip_postprocess),
            "flip_convention": flip_convention,
            "min_depth": min_depth,
            "max_depth": max_depth,
            "crop": None,
            "median_scaling": False,
            "depth_pooling": pooling,
        },
        "metrics": metrics,
        "seconds": time.perf_counter() - start,
        "outputs": {"json": json_path, "per_image_csv": per_image_csv},
    }
    return _finish(results, json_path, print_table)
