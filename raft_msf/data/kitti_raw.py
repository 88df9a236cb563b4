"""KITTI raw stereo-video dataset for self-supervised training (Self-Mono-SF / RAFT-MSF).

Layout (REFERENCE.md §6.1, unmodified raw tree)::

    <root>/<date>/calib_cam_to_cam.txt
    <root>/<date>/<date>_drive_XXXX_sync/image_02/data/<10-digit id>.png|jpg   (left colour)
    <root>/<date>/<date>_drive_XXXX_sync/image_03/data/<10-digit id>.png|jpg   (right colour)

A split line ``<drive> <id>`` gives the sample (l1, l2, r1, r2) = (image_02 id, image_02 id+1,
image_03 id, image_03 id+1). Pairs are kept only if all four files exist (a warning says how
many were dropped). Intrinsics: K_l = P_rect_02[:3, :3], K_r = P_rect_03[:3, :3] of the date's
calibration file, parsed once per date at construction.

Per item, with a random generator seeded from (seed, epoch, index):

1. random crop to ``crop_size`` (top-left corner uniform over all positions), K: c -= offset;
2. with probability ``flip_prob``, a horizontal flip that swaps the views, so that the result
   is again a left/right pair: new left = flipped right, new right = flipped left, and
   K_l' = flip(K_r), K_r' = flip(K_l) with c_x -> W-1-c_x (``geometry.flip_intrinsics``,
   pixel centres at integers), or c_x -> W - c_x with ``flip_convention="release"`` (as
   Self-Mono-SF's and the release's datasets/kitti_raw_monosf.py write it).

Decisions:

* Image smaller than ``crop_size`` (in either dimension): ``ValueError`` naming the file and
  the sizes, in both ``on_error`` modes; it is a configuration error (every KITTI raw image is
  at least 370x1224), not a corrupt sample. Use ``crop_size=None`` to keep full images (they
  can then only be batched if all have one size).
* ``on_error="raise"`` (default): an unreadable, missing or corrupt image raises with the file
  path in the message (the original exception type is kept when possible).
  ``on_error="skip"``: a warning with the path, then the next index (index+1, index+2, ...
  modulo the length) is tried, up to ``max_skip`` times; the replacement is itself
  deterministic (its own (seed, epoch, index) draw) and its ``index``/``name`` fields say
  which sample it is.
* The epoch comes from ``set_epoch(epoch)`` or, more robustly with persistent DataLoader
  workers (whose dataset copies never see a later ``set_epoch``), from the index itself:
  ``dataset[(index, epoch)]``. ``raft_msf.data.loader`` samplers yield such tuples.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from .. import geometry
from .splits import CAMERAS, FramePair, read_pair_list

__all__ = ["KittiRawDataset", "CALIB_FILE_NAME"]

PathLike = Union[str, "os.PathLike[str]"]
CALIB_FILE_NAME = "calib_cam_to_cam.txt"
_EXT_PREFERENCE = ("png", "jpg")  # "auto": png wins when both exist


def _with_path(err: Exception, path: Path) -> Exception:
    """``err`` whose message names ``path`` (same exception type when it can be rebuilt)."""
    if str(path) in str(err):
        return err
    msg = f"{err} (file: {path})"
    if isinstance(err, FileNotFoundError):
        return FileNotFoundError(err.errno or 2, msg, str(path))
    try:
        return type(err)(msg)
    except Exception:  # exotic constructor
        return RuntimeError(msg)


class KittiRawDataset(Dataset):
    """KITTI raw stereo pairs (l1, l2, r1, r2) with intrinsics, random crop and swap-flip.

    Args:
        root: KITTI raw root (the folder holding the date folders).
        split_file: a pair-list file (``<drive> <10-digit id>`` per line) or a sequence of
            (drive, id) pairs.
        image_ext: ``"png"``, ``"jpg"`` or ``"auto"`` (per file, png preferred if both exist).
        crop_size: (height, width) of the random crop, or None for no crop.
        flip_prob: probability of the view-swapping horizontal flip.
        flip_convention: principal point of a flipped image, ``"pixel"`` (W - 1 - c_x) or
            ``"release"`` (W - c_x); :func:`raft_msf.geometry.flip_intrinsics`.
        seed: base seed; the item draw depends only on (seed, epoch, index).
        on_error: ``"raise"`` or ``"skip"`` (see module docstring).
        max_skip: how many replacement indices ``"skip"`` tries before raising.

    Items are dicts:
        ``l1, l2, r1, r2``: (3, H, W) float32 RGB in [0, 1];
        ``K_l, K_r``: (3, 3) float32 intrinsics of the returned (cropped, flipped) images;
        ``index``: int64 scalar tensor, the dataset index of the sample returned;
        ``name``: ``"<drive> <id>"``;
        ``input_size``: int64 (2,) original (H, W) before cropping;
        ``crop_offset``: int64 (2,) crop top-left (x0, y0) in the original image;
        ``flipped``: bool scalar tensor.
    """

    #: ``dataset[(index, epoch)]`` is supported (used by raft_msf.data.loader.EpochSampler).
    supports_epoch_index = True

    def __init__(
        self,
        root: PathLike,
        split_file: Union[PathLike, Sequence[Tuple[str, str]]],
        image_ext: str = "auto",
        crop_size: Optional[Tuple[int, int]] = (370, 1224),
        flip_prob: float = 0.5,
        seed: int = 0,
        on_error: str = "raise",
        max_skip: int = 16,
        flip_convention: geometry.FlipConvention = "pixel",
    ) -> None:
        super().__init__()
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI raw root not found: {self.root}")
        if image_ext not in ("auto", "png", "jpg"):
            raise ValueError(f"image_ext must be 'auto', 'png' or 'jpg', got {image_ext!r}")
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        if crop_size is not None:
            crop_size = (int(crop_size[0]), int(crop_size[1]))
            if crop_size[0] < 1 or crop_size[1] < 1:
                raise ValueError(f"crop_size must be positive (height, width), got {crop_size}")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if not 0.0 <= flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {flip_prob}")
        geometry.check_flip_convention(flip_convention)
        self.flip_convention = flip_convention
        self.image_ext = image_ext
        self.crop_size = crop_size
        self.flip_prob = float(flip_prob)
        self.seed = int(seed)
        self.on_error = on_error
        self.max_skip = int(max_skip)
        self.epoch = 0

        if isinstance(split_file, (str, os.PathLike)):
            self.split_file: Optional[Path] = Path(split_file)
            pairs = read_pair_list(self.split_file)
        else:
            self.split_file = None
            pairs = [FramePair(str(d), str(f)) for d, f in split_file]

        self._listing: Dict[Tuple[str, str], Dict[str, str]] = {}
        self.samples: List[Tuple[FramePair, Tuple[Path, Path, Path, Path]]] = []
        dropped: List[Tuple[FramePair, Path]] = []
        for pair in pairs:
            paths, missing = self._resolve(pair)
            if missing is not None:
                dropped.append((pair, missing))
            else:
                self.samples.append((pair, paths))
        self._listing = {}  # not needed after construction; keeps pickles (workers) small
        self.num_dropped = len(dropped)
        source = self.split_file if self.split_file is not None else "the given pairs"
        if not self.samples:
            example = f" (e.g. {dropped[0][1]})" if dropped else ""
            raise ValueError(
                f"KittiRawDataset: none of the {len(pairs)} pairs of {source} has all 4 images under "
                f"{self.root} with image_ext={image_ext!r}{example}; expected "
                f"<root>/<date>/<drive>/image_02|image_03/data/<10-digit id>.png|jpg"
            )
        if dropped:
            warnings.warn(
                f"KittiRawDataset: dropped {len(dropped)} of {len(pairs)} pairs of {source} with a missing image "
                f"(first: {dropped[0][0]}: {dropped[0][1]})",
                stacklevel=2,
            )

        # Calibration, once per date: K_l from P_rect_02, K_r from P_rect_03.
        from .calibration import intrinsics_from_calib, read_calib_cam_to_cam

        self._intrinsics: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
        for date in sorted({pair.date for pair, _ in self.samples}):
            calib_path = self.root / date / CALIB_FILE_NAME
            if not calib_path.is_file():
                raise FileNotFoundError(
                    f"KittiRawDataset: calibration file not found: {calib_path} (each date folder of the raw tree "
                    f"needs its {CALIB_FILE_NAME}, from KITTI's <date>_calib.zip)"
                )
            calib = read_calib_cam_to_cam(calib_path)
            K_l = np.asarray(intrinsics_from_calib(calib, camera=2), dtype=np.float64)
            K_r = np.asarray(intrinsics_from_calib(calib, camera=3), dtype=np.float64)
            self._intrinsics[date] = (K_l, K_r)

    # ------------------------------------------------------------------ construction helpers
    def _folder_listing(self, drive_dir: Path, camera: str) -> Dict[str, str]:
        """{10-digit stem: ext} of one image folder (listed once; png preferred in "auto")."""
        key = (str(drive_dir), camera)
        if key not in self._listing:
            found: Dict[str, str] = {}
            data_dir = drive_dir / camera / "data"
            exts = _EXT_PREFERENCE if self.image_ext == "auto" else (self.image_ext,)
            if data_dir.is_dir():
                with os.scandir(data_dir) as it:
                    for entry in it:
                        stem, dot, ext = entry.name.rpartition(".")
                        if dot and ext in exts:
                            if stem not in found or exts.index(ext) < exts.index(found[stem]):
                                found[stem] = ext
            self._listing[key] = found
        return self._listing[key]

    def _resolve(self, pair: FramePair) -> Tuple[Tuple[Path, ...], Optional[Path]]:
        drive_dir = self.root / pair.date / pair.drive
        paths = []
        missing = None
        for camera in CAMERAS:
            listing = self._folder_listing(drive_dir, camera)
            for frame in (pair.frame, pair.next_frame):
                ext = listing.get(frame)
                shown_ext = ext or (self.image_ext if self.image_ext != "auto" else "png|jpg")
                path = drive_dir / camera / "data" / f"{frame}.{shown_ext}"
                if ext is None and missing is None:
                    missing = path
                paths.append(path)
        l1, l2, r1, r2 = paths
        return (l1, l2, r1, r2), missing

    # ------------------------------------------------------------------ dataset protocol
    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Epoch used by ``dataset[index]`` (``dataset[(index, epoch)]`` overrides it)."""
        self.epoch = int(epoch)

    def rng(self, index: int, epoch: Optional[int] = None) -> np.random.Generator:
        """The per-item generator: seeded from (seed, epoch, index) only."""
        epoch = self.epoch if epoch is None else int(epoch)
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        return np.random.default_rng([self.seed, epoch, int(index)])

    def __getitem__(self, item: Union[int, Tuple[int, int]]) -> Dict[str, object]:
        if isinstance(item, (tuple, list)):
            index, epoch = int(item[0]), int(item[1])
        else:
            index, epoch = int(item), self.epoch
        n = len(self.samples)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"KittiRawDataset index {index} out of range for {n} samples")
        if self.on_error == "raise":
            return self._load(index, epoch)
        last_err: Optional[Exception] = None
        for attempt in range(min(self.max_skip, n - 1) + 1):
            j = (index + attempt) % n
            try:
                return self._load(j, epoch)
            except (OSError, ValueError, RuntimeError) as err:
                if isinstance(err, _CropTooLarge):
                    raise
                last_err = err
                warnings.warn(f"KittiRawDataset: skipping sample {j} ({self.samples[j][0]}): {err}", stacklevel=2)
        raise RuntimeError(
            f"KittiRawDataset: {min(self.max_skip, n - 1) + 1} consecutive samples from index {index} failed to load; "
            f"last error: {last_err}"
        ) from last_err

    def _read(self, path: Path) -> np.ndarray:
        from .kitti_png import read_image

        try:
            return read_image(path)
        except Exception as err:  # noqa: BLE001  (re-raised with the path)
            raise _with_path(err, path) from err

    def _load(self, index: int, epoch: int) -> Dict[str, object]:
        pair, paths = self.samples[index]
        images = [self._read(p) for p in paths]
        h, w = images[0].shape[:2]
        for img, p in zip(images, paths):
            if img.shape[:2] != (h, w):
                raise ValueError(
                    f"KittiRawDataset: images of sample {pair} differ in size: {paths[0]} is {h}x{w}, "
                    f"{p} is {img.shape[0]}x{img.shape[1]}"
                )
        rng = self.rng(index, epoch)
        # Always draw the same three numbers, so the stream does not depend on the image size.
        u_x, u_y, u_flip = rng.random(3)
        if self.crop_size is not None:
            ch, cw = self.crop_size
            if h < ch or w < cw:
                raise _CropTooLarge(
                    f"KittiRawDataset: image {paths[0]} is {h}x{w} (HxW), smaller than crop_size {ch}x{cw}; "
                    f"use a smaller crop_size or crop_size=None"
                )
            x0 = min(int(u_x * (w - cw + 1)), w - cw)
            y0 = min(int(u_y * (h - ch + 1)), h - ch)
            images = [img[y0 : y0 + ch, x0 : x0 + cw] for img in images]
        else:
            ch, cw, x0, y0 = h, w, 0, 0
        K_l64, K_r64 = self._intrinsics[pair.date]
        K_l = geometry.crop_intrinsics(torch.from_numpy(K_l64).unsqueeze(0), x0, y0)
        K_r = geometry.crop_intrinsics(torch.from_numpy(K_r64).unsqueeze(0), x0, y0)
        flipped = bool(u_flip < self.flip_prob)
        l1, l2, r1, r2 = images
        if flipped:
            # new left = flipped right, new right = flipped left (a valid stereo pair again)
            l1, l2, r1, r2 = (img[:, ::-1] for img in (r1, r2, l1, l2))
            K_l, K_r = (geometry.flip_intrinsics(K, cw, self.flip_convention) for K in (K_r, K_l))

        def to_tensor(img: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)

        return {
            "l1": to_tensor(l1),
            "l2": to_tensor(l2),
            "r1": to_tensor(r1),
            "r2": to_tensor(r2),
            "K_l": K_l[0].float(),
            "K_r": K_r[0].float(),
            "index": torch.tensor(index, dtype=torch.int64),
            "name": str(pair),
            "input_size": torch.tensor([h, w], dtype=torch.int64),
            "crop_offset": torch.tensor([x0, y0], dtype=torch.int64),
            "flipped": torch.tensor(flipped),
        }

    def __repr__(self) -> str:
        return (
            f"KittiRawDataset(root={str(self.root)!r}, split_file={str(self.split_file)!r}, samples={len(self)}, "
            f"dropped={self.num_dropped}, image_ext={self.image_ext!r}, crop_size={self.crop_size}, "
            f"flip_prob={self.flip_prob}, flip_convention={self.flip_convention!r}, seed={self.seed}, "
            f"on_error={self.on_error!r})"
        )


class _CropTooLarge(ValueError):
    """Image smaller than the crop: a configuration error, raised even with on_error='skip'."""
