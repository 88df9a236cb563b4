"""Split files: parsing (pair list, Eigen test), writing, generation, shipped drive lists."""

from __future__ import annotations

import shutil
import subprocess
from importlib import resources
from pathlib import Path

import pytest

from raft_msf.data import splits
from raft_msf.data.splits import (
    EIGEN_TEST_DRIVES,
    KITTI2015_DRIVES,
    FramePair,
    generate_kitti_split,
    parse_pair_list,
    read_eigen_test_list,
    read_pair_list,
    write_split,
)


def test_kitti2015_drives_shipped_as_package_data():
    ref = resources.files("raft_msf.data").joinpath("splits").joinpath("kitti2015_drives.txt")
    assert ref.is_file()
    lines = [ln.strip() for ln in ref.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(lines) == 29 == len(set(lines)) == len(KITTI2015_DRIVES)
    assert set(lines) == KITTI2015_DRIVES
    assert "2011_09_26_drive_0005_sync" in KITTI2015_DRIVES
    assert "2011_10_03_drive_0047_sync" in KITTI2015_DRIVES
    assert "2011_09_26_drive_0001_sync" not in KITTI2015_DRIVES
    by_date = {}
    for d in KITTI2015_DRIVES:
        by_date[d[:10]] = by_date.get(d[:10], 0) + 1
    assert by_date == {"2011_09_26": 25, "2011_09_28": 1, "2011_09_29": 2, "2011_10_03": 1}


def test_eigen_test_drives_shipped():
    ref = resources.files("raft_msf.data").joinpath("splits").joinpath("eigen_test_drives.txt")
    assert ref.is_file()
    assert len(EIGEN_TEST_DRIVES) == 28
    assert "2011_09_26_drive_0002_sync" in EIGEN_TEST_DRIVES and "2011_10_03_drive_0047_sync" in EIGEN_TEST_DRIVES
    # overlaps with the KITTI 2015 drives (both splits draw from the same raw recordings)
    assert "2011_09_28_drive_0002_sync" in EIGEN_TEST_DRIVES & KITTI2015_DRIVES


def test_shipped_file_not_git_ignored():
    # wheel.packages=["raft_msf"] ships the non-ignored files under the package folder
    # (scikit-build-core filters with .gitignore), so the list must not be ignored.
    folder = Path(splits.__file__).with_name("splits")
    git = shutil.which("git")
    if git is None:
        pytest.skip("git not available")
    for name in ("kitti2015_drives.txt", "eigen_test_drives.txt"):
        path = folder / name
        assert path.is_file()
        res = subprocess.run([git, "check-ignore", "-q", str(path)], cwd=folder, capture_output=True)
        if res.returncode == 128:
            pytest.skip("not a git checkout")
        assert res.returncode == 1, f"{path} is git-ignored, so it would not be installed"


def test_parse_pair_list_good_tolerates_blank_trailing_ws_crlf_comments(tmp_path):
    text = (
        "2011_09_26_drive_0001_sync 0000000000\n"
        "\n"
        "2011_09_26_drive_0001_sync 0000000001   \r\n"
        "# a comment\n"
        "2011_09_28_drive_0002_sync\t0000000107  # trailing comment\n"
        "   \n"
    )
    p = tmp_path / "train.txt"
    p.write_text(text)
    pairs = read_pair_list(p)
    assert pairs == [
        FramePair("2011_09_26_drive_0001_sync", "0000000000"),
        FramePair("2011_09_26_drive_0001_sync", "0000000001"),
        FramePair("2011_09_28_drive_0002_sync", "0000000107"),
    ]
    assert pairs[2].date == "2011_09_28"
    assert pairs[2].next_frame == "0000000108"
    assert str(pairs[0]) == "2011_09_26_drive_0001_sync 0000000000"


@pytest.mark.parametrize(
    "bad_line, fragment",
    [
        ("2011_09_26_drive_0001_sync", "2 fields"),
        ("2011_09_26_drive_0001_sync 0000000000 extra", "2 fields"),
        ("2011_09_26_drive_0001_sync 12", "not a 10-digit number"),
        ("2011_09_26_drive_0001_sync 000000000a", "not a 10-digit number"),
        ("drive_0001_sync 0000000000", "date"),
    ],
)
def test_parse_pair_list_malformed_names_file_and_line(tmp_path, bad_line, fragment):
    p = tmp_path / "bad.txt"
    p.write_text("2011_09_26_drive_0001_sync 0000000000\n\n" + bad_line + "\n")
    with pytest.raises(ValueError) as info:
        read_pair_list(p)
    msg = str(info.value)
    assert f"{p}:3:" in msg
    assert fragment in msg


def test_read_pair_list_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_pair_list(tmp_path / "nope.txt")


def test_write_split_roundtrip_and_atomic(tmp_path):
    pairs = [FramePair("2011_09_26_drive_0001_sync", "0000000000"), ("2011_09_26_drive_0002_sync", "0000000005")]
    out = write_split(tmp_path / "sub" / "s.txt", pairs)
    assert out.read_text() == "2011_09_26_drive_0001_sync 0000000000\n2011_09_26_drive_0002_sync 0000000005\n"
    assert read_pair_list(out) == [tuple(p) for p in pairs]
    assert [p.name for p in out.parent.iterdir()] == ["s.txt"]  # no temporary left behind
    with pytest.raises(ValueError, match="10-digit"):
        write_split(out, [("2011_09_26_drive_0001_sync", "5")])
    assert read_pair_list(out) == [tuple(p) for p in pairs]  # old file intact


def test_read_eigen_test_list(tmp_path):
    p = tmp_path / "eigen_test.txt"
    p.write_text(
        "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg\n"
        "2011_09_30/2011_09_30_drive_0016_sync/image_02/data/0000000000.png  \n"
        "2011_10_03/2011_10_03_drive_0047_sync/image_02/data/0000000791.jpg"  # no final newline
    )
    entries = read_eigen_test_list(p)
    assert len(entries) == 3
    e = entries[0]
    assert (e.date, e.drive, e.camera, e.frame, e.ext) == (
        "2011_09_26",
        "2011_09_26_drive_0002_sync",
        "image_02",
        "0000000069",
        "jpg",
    )
    assert e.relpath == "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg"
    assert entries[2].frame == "0000000791"
    assert entries[1].ext == "png"


@pytest.mark.parametrize(
    "bad",
    [
        "2011_09_26/2011_09_28_drive_0002_sync/image_02/data/0000000069.jpg",  # date mismatch
        "2011_09_26/2011_09_26_drive_0002_sync/image_02/0000000069.jpg",  # no data/
        "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/69.jpg",
        "2011_09_26_drive_0002_sync 0000000069",
    ],
)
def test_read_eigen_test_list_malformed(tmp_path, bad):
    p = tmp_path / "eigen_bad.txt"
    p.write_text("2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg\n" + bad)
    with pytest.raises(ValueError) as info:
        read_eigen_test_list(p)
    assert f"{p}:2:" in str(info.value)


def _touch_drive(root: Path, drive: str, n: int, ext: str = "png", cams=("image_02", "image_03")):
    date = drive[:10]
    for cam in cams:
        d = root / date / drive / cam / "data"
        d.mkdir(parents=True, exist_ok=True)
        for i in range(n):
            (d / f"{i:010d}.{ext}").write_bytes(b"")


def test_generate_kitti_split_excludes_kitti2015_drives_and_lists_0_to_n_minus_2(tmp_path):
    raw = tmp_path / "raw"
    _touch_drive(raw, "2011_09_26_drive_0001_sync", 4, "png")
    _touch_drive(raw, "2011_09_26_drive_0005_sync", 3, "png")  # a KITTI 2015 drive: excluded
    _touch_drive(raw, "2011_09_28_drive_0016_sync", 3, "jpg")
    _touch_drive(raw, "2011_09_29_drive_0026_sync", 5, "png", cams=("image_02",))  # no right camera
    (raw / "2011_09_26" / "calib_cam_to_cam.txt").write_text("")  # files next to drives are ignored
    (raw / "not_a_date").mkdir()
    out = tmp_path / "splits" / "kitti_train.txt"
    train, valid = generate_kitti_split(raw, out)
    assert valid == []
    expected = [("2011_09_26_drive_0001_sync", f"{i:010d}") for i in range(3)] + [
        ("2011_09_28_drive_0016_sync", f"{i:010d}") for i in range(2)
    ]
    assert [tuple(p) for p in train] == expected
    assert [tuple(p) for p in read_pair_list(out)] == expected
    assert not any(p.drive in KITTI2015_DRIVES for p in train)

    # a gap: frame 2 missing in the right camera -> pairs (1, 2) and (2, 3) dropped
    (raw / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_03" / "data" / "0000000002.png").unlink()
    train, _ = generate_kitti_split(raw, out, exclude_drives=())
    frames = {(p.drive, int(p.frame)) for p in train}
    assert ("2011_09_26_drive_0005_sync", 0) in frames  # not excluded any more
    assert {f for d, f in frames if d == "2011_09_26_drive_0001_sync"} == {0}


def test_generate_kitti_split_valid_fraction(tmp_path):
    raw = tmp_path / "raw"
    _touch_drive(raw, "2011_09_26_drive_0001_sync", 21)
    out = tmp_path / "kitti_train.txt"
    train, valid = generate_kitti_split(raw, out, valid_fraction=0.25, seed=3)
    assert len(train) + len(valid) == 20 and len(valid) == 5
    assert not set(train) & set(valid)
    assert read_pair_list(tmp_path / "kitti_train_valid.txt") == valid
    assert train == sorted(train) and valid == sorted(valid)
    again, again_valid = generate_kitti_split(raw, tmp_path / "b.txt", valid_fraction=0.25, seed=3)
    assert again == train and again_valid == valid
    with pytest.raises(ValueError, match="valid_fraction"):
        generate_kitti_split(raw, out, valid_fraction=1.0)


def test_generate_kitti_split_empty_tree_is_actionable(tmp_path):
    (tmp_path / "raw" / "2011_09_26").mkdir(parents=True)
    with pytest.raises(ValueError, match="image_02"):
        generate_kitti_split(tmp_path / "raw", tmp_path / "o.txt")
    with pytest.raises(FileNotFoundError, match="missing_root"):
        generate_kitti_split(tmp_path / "missing_root", tmp_path / "o.txt")


def test_parse_pair_list_string_source():
    with pytest.raises(ValueError, match=r"<mine>:1:"):
        parse_pair_list("x y z", "<mine>")


def test_split_lists_selected_for_the_wheel():
    """scikit-build-core's own file selection (wheel.packages=["raft_msf"]) picks up the lists."""
    pathutil = pytest.importorskip("scikit_build_core.build._pathutil")
    root = Path(splits.__file__).parents[2]
    import os

    cwd = os.getcwd()
    try:
        os.chdir(root)
        files = {
            str(target).replace(os.sep, "/")
            for _, target in pathutil.iter_package_files(
                packages={"raft_msf": "raft_msf"}, include=[], src_exclude=[], target_exclude=[],
                build_dir="build/_probe", mode="default",
            )
        }
    except (TypeError, AttributeError) as err:  # private API changed
        pytest.skip(f"scikit-build-core file-selection API not available: {err}")
    finally:
        os.chdir(cwd)
    assert "raft_msf/data/splits/kitti2015_drives.txt" in files
    assert "raft_msf/data/splits/eigen_test_drives.txt" in files
