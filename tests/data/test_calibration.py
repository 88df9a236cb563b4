"""calib_cam_to_cam parsing and writing, and the KITTI intrinsics tables."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from raft_msf.data.calibration import (
    KITTI_2015_INTRINSICS_BY_WIDTH,
    baseline_from_calib,
    image_size_from_calib,
    intrinsics_from_calib,
    kitti2015_intrinsics_for_width,
    projection_from_calib,
    read_calib_cam_to_cam,
    write_calib_cam_to_cam,
)

# Excerpt in KITTI's own formatting (2011_09_26 rectified projections).
KITTI_EXCERPT = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""

STANDARD_KEYS = {"calib_time", "corner_dist"} | {
    f"{name}_{cam:02d}" for cam in range(4) for name in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect")
}


def test_parse_kitti_format(tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(KITTI_EXCERPT)
    calib = read_calib_cam_to_cam(path)
    assert calib["calib_time"] == "09-Jan-2012 13:57:47"
    assert calib["P_rect_02"].shape == (12,) and calib["P_rect_02"].dtype == np.float64
    K = intrinsics_from_calib(calib)
    np.testing.assert_array_equal(K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    np.testing.assert_array_equal(K, KITTI_2015_INTRINSICS_BY_WIDTH[1242])
    assert projection_from_calib(calib, 3)[0, 3] == -339.5242
    assert baseline_from_calib(calib) == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-12)
    assert baseline_from_calib(calib) == pytest.approx(0.533, abs=1e-3)
    assert image_size_from_calib(calib) == (1242, 375)


def test_write_read_round_trip_all_keys(tmp_path):
    K = np.array([[241.5, 0.0, 204.25], [0.0, 246.125, 59.0], [0.0, 0.0, 1.0]])
    path = write_calib_cam_to_cam(tmp_path / "c" / "000000.txt", K, K, 0.54, (416, 128))
    calib = read_calib_cam_to_cam(path)
    assert set(calib) == STANDARD_KEYS
    np.testing.assert_array_equal(intrinsics_from_calib(calib, 2), K)
    np.testing.assert_array_equal(intrinsics_from_calib(calib, 3), K)
    assert projection_from_calib(calib, 3)[0, 3] == -241.5 * 0.54
    assert projection_from_calib(calib, 2)[:, 3].tolist() == [0.0, 0.0, 0.0]
    assert baseline_from_calib(calib) == pytest.approx(0.54, rel=1e-15)
    assert image_size_from_calib(calib) == (416, 128)
    assert calib["R_rect_00"].tolist() == np.eye(3).reshape(-1).tolist()
    assert calib["T_03"].tolist() == [-0.54, 0.0, 0.0] and calib["D_02"].tolist() == [0.0] * 5
    assert sorted(p.name for p in path.parent.iterdir()) == ["000000.txt"]  # no temp file left


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    f=st.floats(1.0, 5000.0), fy=st.floats(1.0, 5000.0), cx=st.floats(-100.0, 3000.0), cy=st.floats(-100.0, 3000.0),
    b=st.floats(0.01, 5.0), w=st.integers(1, 5000), h=st.integers(1, 5000),
)
def test_round_trip_property(tmp_path, f, fy, cx, cy, b, w, h):
    K = np.array([[f, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    calib = read_calib_cam_to_cam(write_calib_cam_to_cam(tmp_path / "c.txt", K, K, b, (w, h)))
    np.testing.assert_array_equal(intrinsics_from_calib(calib), K)  # exact: shortest repr round trip
    assert baseline_from_calib(calib) == pytest.approx(b, rel=1e-12)
    assert image_size_from_calib(calib) == (w, h)


@pytest.mark.parametrize(
    "text, match",
    [
        ("calib_time: x\nP_rect_02 1 2 3\n", r"line 2: expected 'key: values'"),
        ("P_rect_02: 1 2 3 4 5 6 7 8 9 10 11\n", r"line 1: expected 12 values for 'P_rect_02', got 11"),
        ("K_02: 1 2 three 4 5 6 7 8 9\n", r"line 1: expected numbers for 'K_02'.*three"),
        (": 1 2\n", r"line 1: expected 'key: values'"),
        ("T_02: 1 2 3\nT_02: 1 2 3\n", r"line 2: key 'T_02' appears twice"),
        ("\n\n", "empty"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, match):
    path = tmp_path / "bad_calib.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_calib_cam_to_cam(path)
    assert "bad_calib.txt" in str(info.value)


def test_missing_file_and_keys(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_calib_cam_to_cam(tmp_path / "missing.txt")
    path = tmp_path / "c.txt"
    path.write_text("P_rect_02: " + " ".join(["1"] * 12) + "\n")
    calib = read_calib_cam_to_cam(path)
    with pytest.raises(KeyError, match="P_rect_03"):
        baseline_from_calib(calib)
    with pytest.raises(ValueError, match="3x3"):
        write_calib_cam_to_cam(tmp_path / "x.txt", np.eye(2), np.eye(3), 0.5, (10, 10))
    with pytest.raises(ValueError, match="baseline"):
        write_calib_cam_to_cam(tmp_path / "x.txt", np.eye(3), np.eye(3), -1.0, (10, 10))
    assert not (tmp_path / "x.txt").exists()


def test_kitti2015_intrinsics_table():
    expected = {1242: (721.5377, 609.5593, 172.8540), 1224: (707.0493, 604.0814, 180.5066),
                1238: (718.3351, 600.3891, 181.5122), 1226: (707.0912, 601.8873, 183.1104),
                1241: (718.8560, 607.1928, 185.2157)}
    assert set(KITTI_2015_INTRINSICS_BY_WIDTH) == set(expected)
    for width, (f, cx, cy) in expected.items():
        K = kitti2015_intrinsics_for_width(width)
        np.testing.assert_array_equal(K, [[f, 0, cx], [0, f, cy], [0, 0, 1]])
    kitti2015_intrinsics_for_width(1242)[0, 0] = -1.0  # a copy: the table is unchanged
    assert KITTI_2015_INTRINSICS_BY_WIDTH[1242][0, 0] == 721.5377
    with pytest.raises(ValueError, match=r"width 416.*1242 \(2011_09_26\)"):
        kitti2015_intrinsics_for_width(416)
