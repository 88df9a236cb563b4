"""Atomic writers: the target is replaced whole or not at all, and no temporary file is left."""

import numpy as np
import pytest

from raft_msf.io_utils import atomic_path, atomic_save_image, atomic_save_png, atomic_write_bytes, atomic_write_text


def test_write_bytes_and_text_replace_whole_file(tmp_path):
    target = tmp_path / "sub" / "f.txt"
    atomic_write_text(target, "first\n")
    assert target.read_text() == "first\n"
    atomic_write_bytes(target, b"second")
    assert target.read_bytes() == b"second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["f.txt"]


def test_failure_keeps_old_file_and_removes_temp(tmp_path):
    target = tmp_path / "ckpt.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half-writ")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.bin"]


def test_atomic_path_suffix_for_numpy(tmp_path):
    target = tmp_path / "a.npy"
    with atomic_path(target, suffix=".npy") as tmp:
        np.save(tmp, np.arange(3))
    np.testing.assert_array_equal(np.load(target), np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]


def test_png_and_bad_inputs(tmp_path):
    import cv2

    image = (np.arange(2 * 3 * 3) * 7 % 256).astype(np.uint8).reshape(2, 3, 3)
    atomic_save_png(tmp_path / "x.png", image)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "x.png"), cv2.IMREAD_UNCHANGED), image)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        atomic_save_png(tmp_path / "y.png", image.astype(np.float32))
    with pytest.raises(ValueError, match="extension"):
        atomic_save_image(tmp_path / "y.bmpx", image)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.png"]
