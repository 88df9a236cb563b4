"""KITTI Scene Flow 2015 reader (training and testing splits).

Layout (REFERENCE.md §6.5)::

    <root>/[data_scene_flow/ | kitti2015/]<split>/
        image_2/XXXXXX_10.png, XXXXXX_11.png     left colour, frames t and t+1
        image_3/XXXXXX_10.png, XXXXXX_11.png     right colour
        disp_occ_0/XXXXXX_10.png                  disparity of t (training only)
        disp_occ_1/XXXXXX_10.png                  disparity of t+1 at frame-t pixels (the D2 target)
        flow_occ/XXXXXX_10.png                    optical flow t -> t+1
        disp_noc_0, disp_noc_1, flow_noc          non-occluded variants (optional)
        obj_map/XXXXXX_10.png                     uint8 object ids, 0 = background (optional)
        calib_cam_to_cam/XXXXXX.txt               per-frame calibration (optional)

``root`` may be the folder holding ``data_scene_flow/`` (or ``kitti2015/``), the folder holding
``training/`` and ``testing/``, or the split folder itself.

Intrinsics: ``P_rect_02[:3, :3]`` of the frame's ``calib_cam_to_cam/XXXXXX.txt`` when the file
exists (``intrinsics="auto"``), else the Self-Mono-SF rule image width -> recording date
(:func:`raft_msf.data.calibration.kitti2015_intrinsics_for_width`). On real KITTI both give
the same K. ``intrinsics="width"`` forces the table, ``"calib"`` requires the files.

Missing or malformed ground truth raises :class:`Kitti2015Error` naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from .calibration import intrinsics_from_calib, kitti2015_intrinsics_for_width, read_calib_cam_to_cam
from .kitti_png import read_disparity_png, read_flow_png, read_image

__all__ = [
    "Kitti2015Error",
    "Kitti2015Sample",
    "Kitti2015Dataset",
    "REQUIRED_GT",
    "OPTIONAL_GT",
    "find_kitti2015_split",
]

#: Ground-truth folders every training frame must have.
REQUIRED_GT = ("disp_occ_0", "disp_occ_1", "flow_occ")
#: Ground-truth folders read when the folder exists (all frames must then have the file).
OPTIONAL_GT = ("disp_noc_0", "disp_noc_1", "flow_noc")
_FLOW_KEYS = ("flow_occ", "flow_noc")

PathLike = Union[str, Path]


class Kitti2015Error(ValueError):
    """A KITTI 2015 file is missing or malformed (the message names the file)."""


@dataclass
class Kitti2015Sample:
    """One KITTI 2015 pair.

    Attributes:
        name: frame name, e.g. ``"000000"``.
        image1, image2: left images at t and t+1, uint8 (3, H, W) RGB tensors.
        image1_right, image2_right: right images (None when not loaded).
        K: (3, 3) float32 intrinsics of the left camera at the original image size.
        gt: ground-truth maps by folder name: disparities (H, W) float32 px, flows (H, W, 2) float32 px.
        gt_valid: the matching (H, W) bool valid masks.
        obj_map: (H, W) uint8 object map (0 = background) or None.
    """

    name: str
    image1: Tensor
    image2: Tensor
    K: Tensor
    image1_right: Optional[Tensor] = None
    image2_right: Optional[Tensor] = None
    gt: Dict[str, np.ndarray] = field(default_factory=dict)
    gt_valid: Dict[str, np.ndarray] = field(default_factory=dict)
    obj_map: Optional[np.ndarray] = None

    @property
    def height(self) -> int:
        return int(self.image1.shape[-2])

    @property
    def width(self) -> int:
        return int(self.image1.shape[-1])

    @property
    def has_gt(self) -> bool:
        return all(k in self.gt for k in REQUIRED_GT)

    @property
    def has_noc(self) -> bool:
        return all(k in self.gt_valid for k in OPTIONAL_GT)

    def images_float(self) -> tuple:
        """(image1, image2) as float32 (1, 3, H, W) tensors in [0, 1]."""
        return tuple(img.unsqueeze(0).float().div_(255.0) for img in (self.image1, self.image2))


def find_kitti2015_split(root: PathLike, split: str = "training") -> Path:
    """The folder of ``split`` (the one holding image_2/) under ``root``; Kitti2015Error if none."""
    if split not in ("training", "testing"):
        raise ValueError(f"split must be 'training' or 'testing', got {split!r}")
    root = Path(root)
    candidates = [root / split, root / "data_scene_flow" / split, root / "kitti2015" / split]
    if root.name == split:
        candidates.insert(0, root)
    for c in candidates:
        if (c / "image_2").is_dir():
            return c
    tried = ", ".join(str(c / "image_2") for c in candidates)
    raise Kitti2015Error(f"no KITTI 2015 {split} split under {root}: none of these folders exists: {tried}")


def _to_chw(rgb: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))


class Kitti2015Dataset:
    """KITTI Scene Flow 2015 pairs (map-style: ``len`` and integer indexing).

    Args:
        root: see the module docstring.
        split: ``"training"`` (with GT) or ``"testing"`` (images only).
        indices: frame ids to keep (e.g. ``range(20)`` or ``[0, 5]``); None = every pair found.
            Unknown ids raise Kitti2015Error.
        load_right: also read image_3 (the evaluator does not need it).
        load_gt: read ground truth (training only).
        intrinsics: ``"auto"`` | ``"calib"`` | ``"width"`` (module docstring).
    """

    def __init__(
        self,
        root: PathLike,
        split: str = "training",
        indices: Optional[Sequence[int]] = None,
        *,
        load_right: bool = False,
        load_gt: bool = True,
        intrinsics: str = "auto",
    ) -> None:
        if intrinsics not in ("auto", "calib", "width"):
            raise ValueError(f"intrinsics must be 'auto', 'calib' or 'width', got {intrinsics!r}")
        self.split = split
        self.dir = find_kitti2015_split(root, split)
        self.load_right = bool(load_right)
        self.load_gt = bool(load_gt) and split == "training"
        self.intrinsics = intrinsics

        found = sorted(p.name[: -len("_10.png")] for p in (self.dir / "image_2").glob("*_10.png"))
        found = [n for n in found if n.isdigit()]
        if not found:
            raise Kitti2015Error(f"no XXXXXX_10.png images in {self.dir / 'image_2'}")
        if indices is None:
            self.names: List[str] = found
        else:
            available = set(found)
            wanted = [f"{int(i):06d}" for i in indices]
            missing = [n for n in wanted if n not in available]
            if missing:
                raise Kitti2015Error(
                    f"frames {missing[:10]}{' ...' if len(missing) > 10 else ''} not found in {self.dir / 'image_2'} "
                    f"({len(found)} pairs there, {found[0]}..{found[-1]})"
                )
            self.names = wanted
        self.gt_keys: List[str] = []
        if self.load_gt:
            for key in REQUIRED_GT:
                if not (self.dir / key).is_dir():
                    raise Kitti2015Error(f"missing ground-truth folder {self.dir / key} (needed for {split} evaluation)")
            self.gt_keys = list(REQUIRED_GT) + [k for k in OPTIONAL_GT if (self.dir / k).is_dir()]
        self.has_obj_map = self.load_gt and (self.dir / "obj_map").is_dir()

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"Kitti2015Dataset({str(self.dir)!r}, split={self.split!r}, pairs={len(self)}, gt={self.gt_keys})"

    def frame_ids(self) -> List[int]:
        return [int(n) for n in self.names]

    def _path(self, folder: str, name: str, frame: str = "10") -> Path:
        return self.dir / folder / f"{name}_{frame}.png"

    def _image(self, folder: str, name: str, frame: str) -> Tensor:
        path = self._path(folder, name, frame)
        try:
            return _to_chw(read_image(path))
        except (FileNotFoundError, ValueError) as exc:
            raise Kitti2015Error(f"cannot read KITTI 2015 image {path}: {exc}") from exc

    def intrinsics_for(self, name: str, width: int) -> np.ndarray:
        """K (3x3 float64) of frame ``name`` whose left image is ``width`` pixels wide."""
        calib = self.dir / "calib_cam_to_cam" / f"{name}.txt"
        if self.intrinsics != "width" and calib.is_file():
            try:
                return intrinsics_from_calib(read_calib_cam_to_cam(calib), camera=2)
            except (KeyError, ValueError) as exc:
                raise Kitti2015Error(f"malformed calibration file {calib}: {exc}") from exc
        if self.intrinsics == "calib":
            raise Kitti2015Error(f"calibration file not found: {calib} (intrinsics='calib')")
        try:
            return kitti2015_intrinsics_for_width(width)
        except ValueError as exc:
            raise Kitti2015Error(f"frame {name}: no {calib} and {exc}") from exc

    def _read_gt(self, key: str, name: str, shape) -> tuple:
        path = self._path(key, name)
        if not path.is_file():
            raise Kitti2015Error(f"missing ground-truth file {path}")
        try:
            value, valid = (read_flow_png if key in _FLOW_KEYS else read_disparity_png)(path)
        except (FileNotFoundError, ValueError) as exc:
            raise Kitti2015Error(f"malformed ground-truth file {path}: {exc}") from exc
        if value.shape[:2] != tuple(shape):
            raise Kitti2015Error(
                f"malformed ground-truth file {path}: size {value.shape[1]}x{value.shape[0]} does not match the "
                f"image size {shape[1]}x{shape[0]}"
            )
        return value, valid

    def _read_obj_map(self, name: str, shape) -> np.ndarray:
        import cv2

        path = self._path("obj_map", name)
        if not path.is_file():
            raise Kitti2015Error(f"missing object map {path}")
        data = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if img is None or img.ndim != 2:
            got = "an unreadable file" if img is None else f"an image of shape {img.shape}"
            raise Kitti2015Error(f"malformed object map {path}: expected a 1-channel PNG, got {got}")
        if img.shape != tuple(shape):
            raise Kitti2015Error(f"malformed object map {path}: size {img.shape[::-1]} does not match the image size")
        return img

    def __getitem__(self, index: int) -> Kitti2015Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        name = self.names[index]
        img1 = self._image("image_2", name, "10")
        img2 = self._image("image_2", name, "11")
        if img1.shape != img2.shape:
            raise Kitti2015Error(
                f"{self._path('image_2', name, '11')} has size {tuple(img2.shape[1:])}, frame t has {tuple(img1.shape[1:])}"
            )
        h, w = img1.shape[-2:]
        K = torch.from_numpy(self.intrinsics_for(name, w).astype(np.float32))
        sample = Kitti2015Sample(name=name, image1=img1, image2=img2, K=K)
        if self.load_right:
            sample.image1_right = self._image("image_3", name, "10")
            sample.image2_right = self._image("image_3", name, "11")
        for key in self.gt_keys:
            sample.gt[key], sample.gt_valid[key] = self._read_gt(key, name, (h, w))
        if self.has_obj_map:
            sample.obj_map = self._read_obj_map(name, (h, w))
        return sample

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]
