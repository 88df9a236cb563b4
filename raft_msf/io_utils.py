"""Atomic file writing helpers, used package-wide.

Every helper writes to a temporary file in the *same directory* as the target (so the final
rename never crosses a file system), flushes and fsyncs it, then ``os.replace``s it onto the
target. A crash or an exception therefore leaves either the old file or the new one, never a
torn file; the temporary file is removed on failure. Missing parent directories are created.

* :func:`atomic_write_bytes` / :func:`atomic_write_text` — whole-file writes.
* :func:`atomic_path` — context manager yielding a temporary path, for writers that want a
  file name (``torch.save``, ``safetensors.torch.save_file``, ``np.save``); the file is moved
  into place when the block exits without an exception.
* :func:`atomic_save_png` / :func:`atomic_save_image` — encode with ``cv2.imencode`` and write
  atomically. Arrays are written exactly as cv2 would write them, i.e. 3-channel arrays are in
  **BGR** order; :func:`raft_msf.data.kitti_png.write_image` takes RGB.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Iterator, Sequence, Union

import numpy as np

__all__ = [
    "PathLike",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_save_png",
    "atomic_save_image",
    "encode_image",
]

PathLike = Union[str, "os.PathLike[str]"]


#: Mode of new files before the umask, as open() uses (mkstemp would give 0600).
_DEFAULT_FILE_MODE = 0o666
#: Attempts at a fresh random temporary name before giving up.
_TEMP_NAME_ATTEMPTS = 100


def _create_temp_file(target: Path, suffix: str) -> Path:
    """Create an empty, new temporary file next to ``target`` (mode 0666 minus the umask)."""
    for _ in range(_TEMP_NAME_ATTEMPTS):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}{suffix}")
        try:
            fd = os.open(str(tmp), os.O_CREAT | os.O_EXCL | os.O_WRONLY, _DEFAULT_FILE_MODE)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"could not create a temporary file next to {target}")


def _fsync_dir(directory: Path) -> None:
    """Best effort: make the rename durable (not possible on every platform)."""
    try:
        fd = os.open(str(directory), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on normal exit move it onto ``path``.

    The caller writes the whole file to the yielded path (by name). If the block raises, the
    temporary file is deleted and ``path`` is left untouched. ``suffix`` lets writers that
    insist on an extension (``np.save`` appends ``.npy`` otherwise) get one.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_temp_file(target, suffix)
    try:
        yield tmp
        # Flush the writer's data to disk before the rename makes it visible.
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(target.parent)


def atomic_write_bytes(path: PathLike, data: Union[bytes, bytearray, memoryview]) -> Path:
    """Write ``data`` to ``path`` atomically; returns the target path."""
    target = Path(path)
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(bytes(data))
    return target


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns the target path."""
    return atomic_write_bytes(path, text.encode(encoding))


def encode_image(array: np.ndarray, ext: str, params: Sequence[int] = ()) -> bytes:
    """Encode ``array`` (cv2 channel order: gray, BGR or BGRA) with ``cv2.imencode``."""
    import cv2

    if not isinstance(array, np.ndarray):
        raise TypeError(f"expected a numpy array to encode as {ext}, got {type(array).__name__}")
    if array.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"expected a uint8 or uint16 array to encode as {ext}, got dtype {array.dtype}")
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise ValueError(f"expected an HxW or HxWxC (C in 1, 3, 4) array to encode as {ext}, got shape {array.shape}")
    ok, buffer = cv2.imencode(ext, np.ascontiguousarray(array), list(params))
    if not ok:
        raise ValueError(f"cv2.imencode could not encode an array of shape {array.shape} and dtype {array.dtype} as {ext}")
    return buffer.tobytes()


def atomic_save_png(path: PathLike, array: np.ndarray) -> Path:
    """Write ``array`` (uint8 or uint16; gray, BGR or BGRA as cv2 expects) as a PNG, atomically."""
    return atomic_write_bytes(path, encode_image(array, ".png"))


def atomic_save_image(path: PathLike, array: np.ndarray, jpeg_quality: int = 95) -> Path:
    """Write ``array`` (cv2 channel order) in the format named by the path's extension, atomically.

    ``.png`` is lossless; ``.jpg``/``.jpeg`` use ``jpeg_quality``.
    """
    import cv2

    ext = Path(path).suffix.lower()
    if ext == ".png":
        return atomic_save_png(path, array)
    if ext in (".jpg", ".jpeg"):
        return atomic_write_bytes(path, encode_image(array, ".jpg", (cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality))))
    raise ValueError(f"cannot tell the image format of {path}: expected a .png, .jpg or .jpeg extension, got {ext or 'none'!r}")
