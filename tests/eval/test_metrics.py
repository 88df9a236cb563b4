"""KITTI 2015 outlier metrics, pooling, depth metrics, velodyne projection, error-map colours."""

from __future__ import annotations

import math

import numpy as np
import pytest

from raft_msf.eval.error_maps import LOG_COLOR_TABLE, disparity_error_image, log_color, normalized_error
from raft_msf.eval.metrics import (
    OUTLIER_ABS_PX,
    OUTLIER_REL,
    DepthMetricAccumulator,
    SceneFlowMetricAccumulator,
    compute_depth_errors,
    disparity_outliers,
    eigen_depth_metrics,
    flow_outliers,
    project_velodyne_to_depth,
)


def test_thresholds_are_the_kitti_ones():
    assert OUTLIER_ABS_PX == 3.0 and OUTLIER_REL == 0.05


@pytest.mark.parametrize(
    "gt, pred, outlier",
    [
        (10.0, 13.0, False),  # e = 3 exactly: not > 3 px
        (10.0, 13.01, True),
        (100.0, 104.0, False),  # 4 px but 4 %
        (100.0, 105.0, False),  # 5 % exactly: not > 5 %
        (100.0, 105.5, True),
        (50.0, 54.0, True),  # 4 px and 8 %
        (50.0, 46.0, True),  # sign does not matter
    ],
)
def test_disparity_outlier_boundaries(gt, pred, outlier):
    _, o = disparity_outliers(np.array([pred]), np.array([gt]))
    assert bool(o[0]) is outlier


@pytest.mark.parametrize(
    "gt, pred, outlier",
    [
        ((100.0, 0.0), (104.0, 0.0), False),  # 4 % of |gt| = 100
        ((30.0, 40.0), (30.0, 44.0), True),  # 4 px of |gt| = 50: 8 %
        ((0.0, 0.0), (3.0, 0.0), False),  # zero GT flow: 3 px exactly is not an outlier
        ((0.0, 0.0), (0.0, 3.5), True),
        ((3.0, 4.0), (6.0, 8.0), True),  # e = 5 > 3, 100 %
    ],
)
def test_flow_outlier_boundaries(gt, pred, outlier):
    _, o = flow_outliers(np.array([[pred]]), np.array([[gt]]))
    assert bool(o[0, 0]) is outlier


def _scene(h=20, w=30, seed=0):
    rng = np.random.default_rng(seed)
    d1 = rng.uniform(20, 60, (h, w)).astype(np.float32)
    d2 = rng.uniform(20, 60, (h, w)).astype(np.float32)
    fl = rng.uniform(-40, 40, (h, w, 2)).astype(np.float32)
    ones = np.ones((h, w), bool)
    return d1, d2, fl, ones


def _update(acc, p1, p2, pf, g1, g2, gf, v1, v2, vf, **kw):
    return acc.update(p1, p2, pf, g1, v1, g2, v2, gf, vf, **kw)


def test_prediction_equal_to_gt_gives_zero():
    d1, d2, fl, ones = _scene()
    acc = SceneFlowMetricAccumulator()
    _update(acc, d1, d2, fl, d1, d2, fl, ones, ones, ones, fx=100.0)
    m = acc.compute()
    for k in ("D1-all", "D2-all", "Fl-all", "SF-all", "D1-EPE", "D2-EPE", "Fl-EPE", "abs_rel", "rmse"):
        assert m[k] == 0.0, k
    assert m["a1"] == 1.0
    assert m["num_images"] == 1 and m["n-SF-all"] == d1.size


def test_known_perturbation_fraction():
    d1, d2, fl, ones = _scene(h=20, w=50)
    n = d1.size  # 1000
    rng = np.random.default_rng(1)
    idx = rng.permutation(n)
    p1 = d1.copy().ravel()
    p1[idx[:130]] += 10.0  # > 3 px and > 5 % of <= 60: 13 % outliers
    p1[idx[130:300]] += 0.5  # small errors, not outliers
    pf = fl.copy().reshape(-1, 2)
    pf[idx[110:180], 0] += 100.0  # 70 flow outliers, 20 of them shared with D1
    acc = SceneFlowMetricAccumulator()
    _update(acc, p1.reshape(d1.shape), d2, pf.reshape(fl.shape), d1, d2, fl, ones, ones, ones)
    m = acc.compute()
    assert m["D1-all"] == pytest.approx(13.0)
    assert m["D2-all"] == 0.0
    assert m["Fl-all"] == pytest.approx(7.0)
    assert m["SF-all"] == pytest.approx((130 + 70 - 20) / 10.0)
    assert m["D1-EPE"] == pytest.approx((130 * 10.0 + 170 * 0.5) / n, rel=1e-5)
    assert m["Fl-EPE"] == pytest.approx(70 * 100.0 / n, rel=1e-5)


def test_pooling_over_pixels_not_images():
    acc = SceneFlowMetricAccumulator()
    per_image = []
    for valid_count, outliers in ((100, 10), (10, 5)):
        g = np.full((1, 200), 20.0)
        v = np.zeros((1, 200), bool)
        v[0, :valid_count] = True
        p = g.copy()
        p[0, :outliers] = 40.0
        fl = np.zeros((1, 200, 2))
        r = acc.update(p, g, fl, g, v, g, v, fl, v)
        per_image.append(r["D1-all"])
    m = acc.compute()
    assert per_image == [pytest.approx(10.0), pytest.approx(50.0)]
    assert m["D1-all"] == pytest.approx(100.0 * 15 / 110)
    assert m["D1-all"] != pytest.approx(np.mean(per_image))
    assert m["n-D1-all"] == 110


def test_sf_counts_over_the_intersection_of_the_three_masks():
    h, w = 1, 10
    g = np.full((h, w), 20.0)
    fl = np.zeros((h, w, 2))
    p1 = g.copy()
    p1[0, [0, 1, 2]] = 40.0  # D1 outliers at 0, 1, 2
    p2 = g.copy()
    p2[0, [3]] = 40.0  # D2 outlier at 3
    pf = fl.copy()
    pf[0, [4, 5], 1] = 10.0  # flow outliers at 4, 5
    v1 = np.ones((h, w), bool)
    v2 = np.ones((h, w), bool)
    v2[0, [0, 1]] = False  # D1 outliers 0, 1 fall outside the SF mask
    vf = np.ones((h, w), bool)
    vf[0, [5, 9]] = False  # flow outlier 5 and pixel 9 fall outside
    acc = SceneFlowMetricAccumulator()
    acc.update(p1, p2, pf, g, v1, g, v2, fl, vf)
    m = acc.compute()
    # SF mask: pixels 2, 3, 4, 6, 7, 8; outliers there: 2 (D1), 3 (D2), 4 (Fl); 0, 1, 5 are outside.
    assert m["n-SF-all"] == 6
    assert m["SF-all"] == pytest.approx(50.0)
    assert m["D1-all"] == pytest.approx(30.0)
    assert m["D2-all"] == pytest.approx(100.0 * 1 / 8)
    assert m["Fl-all"] == pytest.approx(100.0 * 1 / 8)


def test_noc_and_foreground_background_regions():
    h, w = 2, 5
    g = np.full((h, w), 20.0)
    fl = np.zeros((h, w, 2))
    p = g.copy()
    p[0, :] = 40.0  # row 0 all D1 outliers
    ones = np.ones((h, w), bool)
    noc = ones.copy()
    noc[0, :2] = False
    obj = np.zeros((h, w), np.uint8)
    obj[:, 0] = 3  # column 0 is foreground
    acc = SceneFlowMetricAccumulator()
    acc.update(p, g, fl, g, ones, g, ones, fl, ones,
               noc_disp1_valid=noc, noc_disp2_valid=ones, noc_flow_valid=ones, obj_map=obj)
    m = acc.compute()
    assert m["D1-all"] == pytest.approx(50.0)
    assert m["D1-fg"] == pytest.approx(50.0) and m["n-D1-fg"] == 2
    assert m["D1-bg"] == pytest.approx(50.0) and m["n-D1-bg"] == 8
    assert m["n-D1-noc"] == 8 and m["D1-noc"] == pytest.approx(100.0 * 3 / 8)
    assert m["n-D1-noc-fg"] == 1 and m["D1-noc-fg"] == 0.0
    assert m["D1-noc-bg"] == pytest.approx(100.0 * 3 / 7)
    assert m["SF-noc"] == pytest.approx(100.0 * 3 / 8)


def test_regions_dropped_unless_every_image_has_them():
    d1, d2, fl, ones = _scene(4, 4)
    acc = SceneFlowMetricAccumulator()
    acc.update(d1, d2, fl, d1, ones, d2, ones, fl, ones, obj_map=np.zeros((4, 4), np.uint8),
               noc_disp1_valid=ones, noc_disp2_valid=ones, noc_flow_valid=ones)
    acc.update(d1, d2, fl, d1, ones, d2, ones, fl, ones)
    m = acc.compute()
    assert "D1-all" in m and "D1-bg" not in m and "D1-noc" not in m


def test_shape_mismatch_is_reported():
    d1, d2, fl, ones = _scene(4, 4)
    acc = SceneFlowMetricAccumulator()
    with pytest.raises(ValueError, match="pred_disp2"):
        acc.update(d1, d2[:3], fl, d1, ones, d2, ones, fl, ones)


def test_non_finite_predictions_are_outliers():
    d1, d2, fl, ones = _scene(2, 2)
    p = d1.copy()
    p[0, 0] = np.nan
    acc = SceneFlowMetricAccumulator()
    acc.update(p, d2, fl, d1, ones, d2, ones, fl, ones)
    assert acc.compute()["D1-all"] == pytest.approx(25.0)


def test_depth_errors_hand_computed():
    e = compute_depth_errors(np.array([10.0, 20.0]), np.array([12.0, 15.0]))
    assert e["abs_rel"] == pytest.approx((0.2 + 0.25) / 2)
    assert e["sq_rel"] == pytest.approx((4 / 10 + 25 / 20) / 2)
    assert e["rmse"] == pytest.approx(math.sqrt(14.5))
    assert e["rmse_log"] == pytest.approx(math.sqrt((math.log(10 / 12) ** 2 + math.log(20 / 15) ** 2) / 2))
    assert e["a1"] == 0.5 and e["a2"] == 1.0 and e["a3"] == 1.0


def test_depth_pooling_image_vs_pixel_and_caps():
    acc_i = DepthMetricAccumulator(pooling="image")
    acc_p = DepthMetricAccumulator(pooling="pixel")
    a = (np.array([[11.0, 10.0, 10.0, 10.0]]), np.array([[10.0, 10.0, 10.0, 10.0]]))  # abs_rel 0.025
    b = (np.array([[100.0]]), np.array([[40.0]]))  # prediction clamped to 80: abs_rel 1.0
    for acc in (acc_i, acc_p):
        acc.update(*a)
        acc.update(*b)
    assert acc_i.compute()["abs_rel"] == pytest.approx((0.025 + 1.0) / 2)
    assert acc_p.compute()["abs_rel"] == pytest.approx((0.1 + 1.0) / 5)
    assert acc_p.compute()["rmse"] == pytest.approx(math.sqrt((1 + 40**2) / 5))


def test_kitti_split_depth_from_disparity():
    fx = 700.0
    g = np.array([[50.0, 20.0]])
    p = np.array([[40.0, 20.0]])
    v = np.ones_like(g, bool)
    z = np.zeros((1, 2, 2))
    acc = SceneFlowMetricAccumulator()
    acc.update(p, g, z, g, v, g, v, z, v, fx=fx)
    m = acc.compute()
    zg = fx * 0.54 / 50.0
    zp = fx * 0.54 / 40.0
    assert m["abs_rel"] == pytest.approx(abs(zg - zp) / zg / 2)


def test_eigen_metrics_mask_gt_range():
    gt = np.array([[0.0, 10.0, 90.0, 20.0]])
    pred = np.array([[5.0, 10.0, 5.0, 10.0]])
    m = eigen_depth_metrics([pred], [gt])
    assert m["abs_rel"] == pytest.approx((0.0 + 0.5) / 2)
    assert m["num_images"] == 1


def _velo_calib(f=100.0, cx=50.0, cy=25.0):
    # Velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd).
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    v2c = {"R": R.ravel(), "T": np.zeros(3)}
    P = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=float)
    c2c = {"R_rect_00": np.eye(3).ravel(), "P_rect_02": P.ravel()}
    return v2c, c2c


def test_project_velodyne_to_depth():
    v2c, c2c = _velo_calib()
    pts = np.array(
        [
            [10.0, 0.0, 0.0, 0.3],  # -> pixel (50, 25) -> round - 1 -> (49, 24), depth 10
            [-10.0, 0.0, 0.0, 0.3],  # behind: dropped
            [20.0, -2.0, 0.0, 0.1],  # u = 50 + 100 * 2 / 20 = 60 -> 59, v = 24, depth 20
            [30.0, -3.0, 0.0, 0.1],  # same pixel as the previous point: the last one wins
            [1.0, -5.0, 0.0, 0.1],  # u = 550: outside
        ]
    )
    depth = project_velodyne_to_depth(pts, v2c, c2c, (50, 100))
    assert depth.shape == (50, 100) and depth.dtype == np.float32
    assert depth[24, 49] == pytest.approx(10.0)
    assert depth[24, 59] == pytest.approx(30.0)
    assert np.count_nonzero(depth) == 2


def test_project_velodyne_reads_calib_files(tmp_path):
    v2c, c2c = _velo_calib()
    (tmp_path / "v2c.txt").write_text("calib_time: 15-Mar-2012 11:37:16\nR: " + " ".join(map(str, v2c["R"])) + "\nT: 0 0 0\n")
    (tmp_path / "c2c.txt").write_text(
        "R_rect_00: " + " ".join(map(str, c2c["R_rect_00"])) + "\nP_rect_02: " + " ".join(map(str, c2c["P_rect_02"])) + "\n"
    )
    depth = project_velodyne_to_depth(np.array([[10.0, 0, 0, 1]]), tmp_path / "v2c.txt", tmp_path / "c2c.txt", (50, 100))
    assert depth[24, 49] == pytest.approx(10.0)
    with pytest.raises(KeyError, match="P_rect_03"):
        project_velodyne_to_depth(np.zeros((1, 4)), v2c, c2c, (5, 5), camera=3)


# ---- error-map colours ----------------------------------------------------------------------


def test_log_colour_bins():
    assert tuple(log_color(0.0)) == (49, 54, 149)
    assert tuple(log_color(0.0625)) == (69, 117, 180)
    assert tuple(log_color(0.999)) == (224, 243, 248)
    assert tuple(log_color(1.0)) == (254, 224, 144)  # the outlier boundary starts the warm colours
    assert tuple(log_color(1e6)) == (165, 0, 38)
    assert len(LOG_COLOR_TABLE) == 10
    # n = min(e / 3, 20 e / |gt|): e = 3 px at gt = 10 (30 %) -> 1.0; e = 4 at gt = 100 (4 %) -> 0.8
    assert normalized_error(np.array(3.0), np.array(10.0)) == pytest.approx(1.0)
    assert normalized_error(np.array(4.0), np.array(100.0)) == pytest.approx(0.8)


def test_disparity_error_image_painting():
    gt = np.full((3, 4), 20.0)
    pred = gt.copy()
    pred[1, 2] = 60.0  # the right centre is an outlier (n = min(40/3, 40) > 8)
    valid = np.ones((3, 4), bool)
    img = disparity_error_image(pred, gt, valid)
    blue, red = (49, 54, 149), (215, 48, 39)
    # centres (1, 1) then (1, 2) in raster order; the later one overwrites columns 1..3
    assert all(tuple(img[r, 0]) == blue for r in range(3))
    assert all(tuple(img[r, c]) == red for r in range(3) for c in (1, 2, 3))
    g3 = np.full((3, 3), 20.0)
    noc = np.ones((3, 3), bool)
    noc[1, 1] = False  # occluded: colour halved (truncated like the devkit's uint8 cast)
    img = disparity_error_image(g3, g3, np.pad(np.ones((1, 1), bool), 1), noc_valid=noc)
    assert (img == np.array([24, 27, 74], np.uint8)).all()
    with pytest.raises(ValueError, match="shape"):
        disparity_error_image(gt, gt, np.ones((3, 3), bool))
    assert disparity_error_image(gt, gt, np.zeros((3, 4), bool)).max() == 0


def test_flow_outlier_threshold_is_relative_to_the_gt_magnitude():
    """KITTI: an outlier needs |err| > 3 px AND |err| > 5 % of the GT magnitude (not the prediction's)."""
    gt, pred = np.array([[[70.0, 0.0]]]), np.array([[[66.6, 0.0]]])  # |err| 3.4 px: 4.9 % of gt, 5.1 % of pred
    assert not flow_outliers(pred, gt)[1][0, 0]
    assert flow_outliers(gt, pred)[1][0, 0]
