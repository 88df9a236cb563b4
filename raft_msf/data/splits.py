"""KITTI raw split files: parsing, writing and generating them.

Two formats are used by Self-Mono-SF / RAFT-MSF (REFERENCE.md §6.2):

* **Pair lists** (KITTI split, Eigen train/valid): one pair per line,
  ``<drive> <10-digit frame id>``, e.g. ``2011_09_26_drive_0001_sync 0000000000``. The date
  folder is the first 10 characters of the drive; the second frame of the pair is id + 1.
* **Eigen test list**: one image path per line relative to the raw root,
  ``2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg`` (the last line of the
  shipped file has no trailing newline).

Blank lines, trailing whitespace, Windows line ends and ``#`` comments are tolerated; any other
malformed line raises ``ValueError`` naming the file and the 1-based line number.

``KITTI2015_DRIVES`` (the 29 raw drives holding KITTI Scene Flow 2015 frames, excluded from the
KITTI split) and ``EIGEN_TEST_DRIVES`` (the 28 Eigen test drives, excluded from the Eigen split:
``generate_kitti_split(..., exclude_drives=EIGEN_TEST_DRIVES)``) are read from the package data
files ``raft_msf/data/splits/kitti2015_drives.txt`` and ``eigen_test_drives.txt``.
"""

from __future__ import annotations

import os
import re
from importlib import resources
from pathlib import Path
from typing import Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..io_utils import atomic_write_text

__all__ = [
    "FramePair",
    "EigenTestEntry",
    "KITTI2015_DRIVES",
    "EIGEN_TEST_DRIVES",
    "CAMERAS",
    "IMAGE_EXTENSIONS",
    "read_drive_list",
    "load_package_list",
    "parse_pair_list",
    "read_pair_list",
    "write_split",
    "read_eigen_test_list",
    "list_drive_frames",
    "find_drives",
    "generate_kitti_split",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Left and right colour cameras of KITTI raw.
CAMERAS = ("image_02", "image_03")
#: Image extensions accepted in a raw tree (Self-Mono-SF converts png -> jpg; the raw tree is png).
IMAGE_EXTENSIONS = ("png", "jpg")

_DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_\S+$")
_FRAME_RE = re.compile(r"^\d{10}$")
_EIGEN_RE = re.compile(
    r"^(?P<date>\d{4}_\d{2}_\d{2})/(?P<drive>(?P=date)_\S+?)/(?P<camera>image_0[0-3])/data/"
    r"(?P<frame>\d{10})\.(?P<ext>jpg|jpeg|png)$"
)


class FramePair(NamedTuple):
    """One training pair: frame ``frame`` and ``frame + 1`` of ``drive`` (both cameras)."""

    drive: str
    frame: str  # 10-digit zero-padded id of the first frame

    @property
    def date(self) -> str:
        """Date folder: the first 10 characters of the drive name."""
        return self.drive[:10]

    @property
    def next_frame(self) -> str:
        """10-digit id of the second frame of the pair (id + 1)."""
        return f"{int(self.frame) + 1:010d}"

    def __str__(self) -> str:  # the pair-list line
        return f"{self.drive} {self.frame}"


class EigenTestEntry(NamedTuple):
    """One line of the Eigen test list."""

    date: str
    drive: str
    camera: str
    frame: str
    ext: str

    @property
    def relpath(self) -> str:
        return f"{self.date}/{self.drive}/{self.camera}/data/{self.frame}.{self.ext}"


def _strip_line(raw: str) -> str:
    """The meaningful part of a line: '#' comments removed, whitespace (incl. '\\r') stripped."""
    return raw.split("#", 1)[0].strip()


def read_drive_list(path: PathLike) -> List[str]:
    """Drive names, one per line ('#' comments and blank lines ignored)."""
    text = Path(path).read_text()
    return _parse_drive_lines(text, str(path))


def _parse_drive_lines(text: str, source: str) -> List[str]:
    drives = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = _strip_line(raw)
        if not line:
            continue
        if not _DRIVE_RE.match(line):
            raise ValueError(f"{source}:{lineno}: expected a drive name like '2011_09_26_drive_0001_sync', got {raw!r}")
        drives.append(line)
    return drives


def load_package_list(name: str) -> List[str]:
    """Drive list shipped as package data in ``raft_msf/data/splits/<name>``."""
    ref = resources.files("raft_msf.data").joinpath("splits").joinpath(name)
    return _parse_drive_lines(ref.read_text(), f"raft_msf/data/splits/{name}")


#: The 29 KITTI raw drives that hold KITTI Scene Flow 2015 frames (REFERENCE.md §6.2).
KITTI2015_DRIVES: frozenset = frozenset(load_package_list("kitti2015_drives.txt"))
#: The 28 KITTI raw drives of the Eigen test split (697 images); excluded from Eigen train/valid.
EIGEN_TEST_DRIVES: frozenset = frozenset(load_package_list("eigen_test_drives.txt"))


def parse_pair_list(text: str, source: str = "<string>") -> List[FramePair]:
    """Parse pair-list text (``<drive> <10-digit id>`` per line). ``source`` names it in errors."""
    pairs = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = _strip_line(raw)
        if not line:
            continue
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(
                f"{source}:{lineno}: expected '<drive> <10-digit frame id>' (2 fields), got {len(fields)} fields: {raw!r}"
            )
        drive, frame = fields
        if not _DRIVE_RE.match(drive):
            raise ValueError(
                f"{source}:{lineno}: drive {drive!r} does not start with a 'YYYY_MM_DD' date "
                f"(expected e.g. '2011_09_26_drive_0001_sync'): {raw!r}"
            )
        if not _FRAME_RE.match(frame):
            raise ValueError(f"{source}:{lineno}: frame id {frame!r} is not a 10-digit number: {raw!r}")
        pairs.append(FramePair(drive, frame))
    return pairs


def read_pair_list(path: PathLike) -> List[FramePair]:
    """Read a pair-list split file (KITTI split / Eigen train or valid format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file not found: {path}")
    return parse_pair_list(path.read_text(), str(path))


def write_split(path: PathLike, pairs: Iterable[Union[FramePair, Tuple[str, str]]]) -> Path:
    """Write pairs in the pair-list format, atomically (temporary file, then ``os.replace``).

    Each pair is validated (same rules as :func:`parse_pair_list`); returns the path.
    """
    path = Path(path)
    lines = []
    for i, pair in enumerate(pairs):
        drive, frame = pair
        line = f"{drive} {frame}"
        parse_pair_list(line, f"write_split({path}) item {i}")  # validates
        lines.append(line + "\n")
    atomic_write_text(path, "".join(lines))
    return path


def read_eigen_test_list(path: PathLike) -> List[EigenTestEntry]:
    """Read the Eigen test list (``<date>/<drive>/image_0x/data/<10-digit id>.<ext>`` per line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Eigen test list not found: {path}")
    entries = []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = _strip_line(raw)
        if not line:
            continue
        m = _EIGEN_RE.match(line)
        if m is None:
            raise ValueError(
                f"{path}:{lineno}: expected '<date>/<date>_drive_XXXX_sync/image_0x/data/<10-digit id>.jpg', got {raw!r}"
            )
        entries.append(EigenTestEntry(m["date"], m["drive"], m["camera"], m["frame"], m["ext"]))
    return entries


def list_drive_frames(drive_dir: PathLike, camera: str, extensions: Sequence[str] = IMAGE_EXTENSIONS) -> List[int]:
    """Sorted frame numbers of ``<drive_dir>/<camera>/data/<10-digit id>.<ext>`` (any given ext)."""
    data_dir = Path(drive_dir) / camera / "data"
    if not data_dir.is_dir():
        return []
    exts = {e.lower().lstrip(".") for e in extensions}
    frames = set()
    with os.scandir(data_dir) as it:
        for entry in it:
            stem, _, ext = entry.name.partition(".")
            if ext.lower() in exts and _FRAME_RE.match(stem):
                frames.add(int(stem))
    return sorted(frames)


def find_drives(raw_root: PathLike) -> List[Path]:
    """All ``<raw_root>/<YYYY_MM_DD>/<YYYY_MM_DD>_*`` drive folders, sorted by name."""
    raw_root = Path(raw_root)
    if not raw_root.is_dir():
        raise FileNotFoundError(f"KITTI raw root not found: {raw_root}")
    drives = []
    for date_dir in sorted(p for p in raw_root.iterdir() if p.is_dir() and _DATE_RE.match(p.name)):
        for drive_dir in sorted(p for p in date_dir.iterdir() if p.is_dir() and p.name.startswith(date_dir.name + "_")):
            drives.append(drive_dir)
    return drives


def generate_kitti_split(
    raw_root: PathLike,
    out_path: PathLike,
    exclude_drives: Iterable[str] = KITTI2015_DRIVES,
    valid_fraction: float = 0.0,
    valid_path: Optional[PathLike] = None,
    seed: int = 0,
) -> Tuple[List[FramePair], List[FramePair]]:
    """Generate the KITTI split from a raw tree, as Self-Mono-SF's ``prepare_train_data.py`` does.

    Every drive ``<raw_root>/<date>/<date>_*`` not in ``exclude_drives`` that has both
    ``image_02`` and ``image_03`` (png or jpg) contributes the frames ``i`` for which frames ``i``
    and ``i + 1`` exist in both cameras: for a complete drive of n frames, 0..n-2.

    With ``valid_fraction > 0`` a random subset (``seed``) of that fraction of the pairs goes to
    ``valid_path`` (default: ``out_path`` with ``_valid`` appended to the stem) and the rest to
    ``out_path``; like Self-Mono-SF's kitti_train/kitti_valid, the subsets share drives (frames
    are split, not drives). Files are sorted and written atomically. Returns (train, valid).
    """
    if not 0.0 <= valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    excluded = set(exclude_drives)
    pairs: List[FramePair] = []
    for drive_dir in find_drives(raw_root):
        if drive_dir.name in excluded:
            continue
        left = set(list_drive_frames(drive_dir, CAMERAS[0]))
        right = set(list_drive_frames(drive_dir, CAMERAS[1]))
        both = left & right
        pairs.extend(FramePair(drive_dir.name, f"{i:010d}") for i in sorted(both) if i + 1 in both)
    if not pairs:
        raise ValueError(
            f"no frame pairs found under {raw_root}: expected <root>/<date>/<date>_drive_XXXX_sync/"
            f"image_02|image_03/data/<10-digit id>.png|jpg (excluded drives: {len(excluded)})"
        )
    out_path = Path(out_path)
    n_valid = int(round(valid_fraction * len(pairs)))
    if n_valid > 0:
        rng = np.random.default_rng(seed)
        valid_idx = set(rng.choice(len(pairs), size=n_valid, replace=False).tolist())
        train = [p for i, p in enumerate(pairs) if i not in valid_idx]
        valid = [p for i, p in enumerate(pairs) if i in valid_idx]
        if valid_path is None:
            valid_path = out_path.with_name(out_path.stem + "_valid" + out_path.suffix)
        write_split(valid_path, valid)
    else:
        train, valid = pairs, []
    write_split(out_path, train)
    return train, valid
