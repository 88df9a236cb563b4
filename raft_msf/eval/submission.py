"""KITTI Scene Flow 2015 benchmark submission writer.

The benchmark takes a zip with three folders at its root, one PNG per testing pair, in the
KITTI codecs (REFERENCE.md §6.5)::

    disp_0/XXXXXX_10.png   disparity of frame t (D1)
    disp_1/XXXXXX_10.png   disparity of frame t+1 at frame-t pixels (D2)
    flow/XXXXXX_10.png     optical flow t -> t+1 (Fl)

Predictions are made with exactly the evaluation protocol (:func:`~raft_msf.eval.evaluator.predict_kitti_outputs`).
Every pixel is written valid. Disparities are clipped to the codec range (1/256 .. 65535/256 px):
a D2 <= 0 (a point moving behind the camera) is written as 1/256 px rather than as "invalid"
(which the devkit would interpolate); flow is clipped to the codec's ±512 px.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from ..geometry import KITTI_BASELINE_M, FlipConvention, check_flip_convention
from ..io_utils import atomic_path
from ..model.frozen import as_inference_model
from .evaluator import EVAL_SIZE, _progress, predict_kitti_outputs

__all__ = ["SUBMISSION_FOLDERS", "expected_submission_files", "check_submission", "write_submission", "zip_submission"]

PathLike = Union[str, Path]

#: Result folders of a KITTI 2015 scene-flow submission.
SUBMISSION_FOLDERS = ("disp_0", "disp_1", "flow")
_DISP_MIN = 1.0 / 256.0
_DISP_MAX = 65535.0 / 256.0


def expected_submission_files(names: Sequence[str]) -> List[str]:
    """Relative paths (``disp_0/000000_10.png``, ...) a submission for these frames must contain."""
    return [f"{folder}/{name}_10.png" for folder in SUBMISSION_FOLDERS for name in names]


def check_submission(out_dir: PathLike, names: Sequence[str]) -> List[str]:
    """Raise FileNotFoundError listing every expected file missing under out_dir; returns the list."""
    out_dir = Path(out_dir)
    expected = expected_submission_files(names)
    missing = [rel for rel in expected if not (out_dir / rel).is_file()]
    if missing:
        shown = ", ".join(missing[:20]) + (f" ... and {len(missing) - 20} more" if len(missing) > 20 else "")
        raise FileNotFoundError(f"submission {out_dir} is incomplete: {len(missing)} of {len(expected)} files missing: {shown}")
    return expected


def zip_submission(out_dir: PathLike, zip_path: PathLike, names: Sequence[str]) -> Path:
    """Zip the expected files of ``out_dir`` (folders at the archive root), atomically."""
    out_dir = Path(out_dir)
    zip_path = Path(zip_path)
    files = check_submission(out_dir, names)
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(zip_path) as tmp:
        # PNGs are already deflate-compressed: store them.
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for rel in files:
                zf.write(out_dir / rel, arcname=rel)
    return zip_path


def write_submission(
    model,
    test_root: PathLike,
    out_dir: PathLike,
    zip_path: Optional[PathLike] = None,
    *,
    split: str = "testing",
    indices: Optional[Sequence[int]] = None,
    size: Optional[Sequence[int]] = EVAL_SIZE,
    iters: Optional[int] = None,
    flip_postprocess: bool = True,
    bidirectional: bool = True,
    device: Union[str, torch.device] = "cpu",
    progress: bool = True,
    baseline: float = KITTI_BASELINE_M,
    flip_convention: FlipConvention = "pixel",
) -> Dict[str, object]:
    """Predict every pair of the KITTI 2015 ``split`` (testing: 200 on the real benchmark) and write a submission.

    Args:
        model: a RAFT-MSF-like model (see :func:`raft_msf.eval.evaluator.evaluate_kitti2015`).
        test_root: KITTI 2015 root (see :class:`raft_msf.data.kitti2015.Kitti2015Dataset`).
        out_dir: receives ``disp_0/``, ``disp_1/``, ``flow/``.
        zip_path: also write this zip (atomic: temporary file then rename).
        split: ``"testing"`` for the benchmark; ``"training"`` makes a folder that
            :func:`~raft_msf.eval.evaluator.evaluate_predictions` can score.
        Others (``flip_convention`` among them): as ``evaluate_kitti2015``.

    Returns:
        ``{"num_pairs", "out_dir", "zip", "files"}`` after checking that every expected file exists.
    """
    from ..data.kitti2015 import Kitti2015Dataset
    from ..data.kitti_png import write_disparity_png, write_flow_png

    check_flip_convention(flip_convention)
    dataset = Kitti2015Dataset(test_root, split, indices, load_gt=False)
    out_dir = Path(out_dir)
    for folder in SUBMISSION_FOLDERS:
        (out_dir / folder).mkdir(parents=True, exist_ok=True)
    was_training = getattr(model, "training", False)
    if isinstance(model, nn.Module):
        model.to(device).eval()
    try:
        # a fresh snapshot of the model as it is now, packed for the network size
        net = as_inference_model(model, size, 2 if bidirectional else 1)
        for i in _progress(range(len(dataset)), len(dataset), "submission", progress):
            sample = dataset[i]
            pred = predict_kitti_outputs(
                net, sample, size=size, iters=iters, flip_postprocess=flip_postprocess,
                bidirectional=bidirectional, device=device, baseline=baseline, flip_convention=flip_convention,
            )
            ones = np.ones((sample.height, sample.width), dtype=bool)
            for folder, key in (("disp_0", "disp1"), ("disp_1", "disp2")):
                d = np.nan_to_num(pred[key].astype(np.float64), nan=_DISP_MIN, posinf=_DISP_MAX, neginf=_DISP_MIN)
                write_disparity_png(out_dir / folder / f"{sample.name}_10.png", np.clip(d, _DISP_MIN, _DISP_MAX), ones)
            flow = np.nan_to_num(pred["flow"].astype(np.float64), nan=0.0, posinf=511.0, neginf=-512.0)
            write_flow_png(out_dir / "flow" / f"{sample.name}_10.png", np.clip(flow, -512.0, 511.98), ones)
    finally:
        if isinstance(model, nn.Module) and was_training:
            model.train()
    files = check_submission(out_dir, dataset.names)
    zipped = None if zip_path is None else str(zip_submission(out_dir, zip_path, dataset.names))
    return {"num_pairs": len(dataset), "out_dir": str(out_dir), "zip": zipped, "files": files}
