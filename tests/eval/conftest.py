"""Builders for the evaluation tests: tiny KITTI 2015 trees written with the package's codecs."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Sequence

import numpy as np
import pytest

from raft_msf.data.calibration import write_calib_cam_to_cam
from raft_msf.data.kitti_png import write_disparity_png, write_flow_png, write_image
from raft_msf.io_utils import atomic_save_png

TREE_H, TREE_W = 16, 24


def tree_K(h: int = TREE_H, w: int = TREE_W) -> np.ndarray:
    f = 721.5377 * w / 1242.0
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def make_kitti_tree(
    root: Path,
    names: Sequence[str] = ("000000", "000001"),
    *,
    h: int = TREE_H,
    w: int = TREE_W,
    split: str = "training",
    calib: bool = True,
    noc: bool = True,
    obj: bool = True,
    seed: int = 0,
) -> Dict[str, Dict[str, np.ndarray]]:
    """Write a KITTI 2015 split under root/<split>; returns the GT written, per name (on the codec grid)."""
    rng = np.random.default_rng(seed)
    base = root / split
    written: Dict[str, Dict[str, np.ndarray]] = {}
    for name in names:
        for cam in ("image_2", "image_3"):
            for tag in ("10", "11"):
                write_image(base / cam / f"{name}_{tag}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        if calib:
            write_calib_cam_to_cam(base / "calib_cam_to_cam" / f"{name}.txt", tree_K(h, w), tree_K(h, w), 0.54, (w, h))
        if split != "training":
            continue
        d0 = np.round(rng.uniform(1, 60, (h, w)) * 256) / 256
        d1 = np.round(rng.uniform(1, 60, (h, w)) * 256) / 256
        fl = np.round(rng.uniform(-30, 30, (h, w, 2)) * 64) / 64
        v0 = rng.random((h, w)) > 0.2
        v1 = v0 & (rng.random((h, w)) > 0.2)
        vf = rng.random((h, w)) > 0.3
        write_disparity_png(base / "disp_occ_0" / f"{name}_10.png", d0, v0)
        write_disparity_png(base / "disp_occ_1" / f"{name}_10.png", d1, v1)
        write_flow_png(base / "flow_occ" / f"{name}_10.png", fl, vf)
        rec = {"disp_occ_0": d0, "disp_occ_1": d1, "flow_occ": fl, "v_disp_occ_0": v0, "v_disp_occ_1": v1, "v_flow_occ": vf}
        if noc:
            n0, n1, nf = v0 & (rng.random((h, w)) > 0.3), v1 & (rng.random((h, w)) > 0.3), vf & (rng.random((h, w)) > 0.3)
            write_disparity_png(base / "disp_noc_0" / f"{name}_10.png", d0, n0)
            write_disparity_png(base / "disp_noc_1" / f"{name}_10.png", d1, n1)
            write_flow_png(base / "flow_noc" / f"{name}_10.png", fl, nf)
            rec.update(v_disp_noc_0=n0, v_disp_noc_1=n1, v_flow_noc=nf)
        if obj:
            om = np.zeros((h, w), np.uint8)
            om[: h // 2, : w // 3] = 1
            atomic_save_png(base / "obj_map" / f"{name}_10.png", om)
            rec["obj_map"] = om
        written[name] = rec
    return written


@pytest.fixture
def kitti_tree(tmp_path):
    root = tmp_path / "kitti"
    gt = make_kitti_tree(root)
    return root, gt
