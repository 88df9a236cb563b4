import cv2
import numpy as np
import pytest

from raft_msf.viz import (depth_to_color, disparity_to_color, flow_to_color, make_colorwheel, overview_image,
                          save_rgb_png, scene_flow_to_color)


def _one(u, v, max_flow=1.0):
    return flow_to_color(np.array([u, v], dtype=np.float64).reshape(1, 1, 2), max_flow=max_flow)[0, 0].astype(int)


def test_colorwheel_layout():
    wheel = make_colorwheel()
    assert wheel.shape == (55, 3)
    np.testing.assert_array_equal(wheel[0], [255, 0, 0])  # red
    np.testing.assert_array_equal(wheel[15], [255, 255, 0])  # yellow
    np.testing.assert_array_equal(wheel[21], [0, 255, 0])  # green
    np.testing.assert_array_equal(wheel[25], [0, 255, 255])  # cyan
    np.testing.assert_array_equal(wheel[36], [0, 0, 255])  # blue
    np.testing.assert_array_equal(wheel[49], [255, 0, 255])  # magenta


def test_flow_colours_follow_middlebury():
    np.testing.assert_array_equal(_one(1, 0), [255, 0, 0])  # right: red
    np.testing.assert_array_equal(_one(0, 0), [255, 255, 255])  # zero: white
    r, g, b = _one(0, 1)  # down (v > 0): yellow-orange
    assert r == 255 and g > 200 and b == 0
    r, g, b = _one(-1, 0)  # left: cyan-blue
    assert r == 0 and g > 150 and b == 255
    r, g, b = _one(0, -1)  # up: blue-violet
    assert b == 255 and g == 0 and r < 128
    half = _one(0.5, 0)  # half the max: desaturated red
    assert half[0] == 255 and 120 <= half[1] <= 135 and half[1] == half[2]
    assert _one(2, 0, 1.0)[0] == 191  # beyond max_flow: darkened to 75 %


def test_flow_to_color_shapes_and_nan():
    flow = np.random.default_rng(0).normal(size=(5, 7, 2))
    flow[0, 0] = np.nan
    img = flow_to_color(flow)
    assert img.shape == (5, 7, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        flow_to_color(np.zeros((5, 7, 3)))


def test_disparity_and_depth_colormaps_are_rgb():
    disp = np.linspace(1, 100, 6 * 8).reshape(6, 8)
    img = disparity_to_color(disp, vmax=100)
    assert img.shape == (6, 8, 3) and img.dtype == np.uint8
    expected = cv2.cvtColor(cv2.applyColorMap(np.full((1, 1), 255, np.uint8), cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(img[-1, -1], expected[0, 0])  # largest disparity = brightest end (light yellow)
    assert img[-1, -1, 0] > img[-1, -1, 2]  # RGB, not BGR
    assert img[0, 0].sum() < img[-1, -1].sum()
    depth = np.linspace(2, 80, 6 * 8).reshape(6, 8)
    depth[0, 1] = np.inf
    dimg = depth_to_color(depth)
    assert dimg.shape == (6, 8, 3) and dimg.dtype == np.uint8
    assert dimg[0, 0].sum() > dimg[-1, -1].sum()  # near is bright
    np.testing.assert_array_equal(dimg[0, 1], [0, 0, 0])


def test_scene_flow_to_color():
    sf = np.zeros((2, 3, 3))
    sf[0, 0] = [1, 0, 0]
    sf[0, 1] = [0, 0, -1]
    img = scene_flow_to_color(sf, max_motion=1.0)
    assert img.shape == (2, 3, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[1, 1], [128, 128, 128])
    np.testing.assert_array_equal(img[0, 0], [255, 128, 128])
    np.testing.assert_array_equal(img[0, 1], [128, 128, 0])


def test_overview_image():
    a = np.full((20, 30, 3), 200, np.uint8)
    b = np.zeros((10, 15), np.uint8)
    grid = overview_image([("a", a), ("b", b), ("c", a)], columns=2, title_height=12, gap=2)
    assert grid.dtype == np.uint8 and grid.shape == (2 * 32 + 2, 2 * 30 + 2, 3)
    assert grid[12:32, :30].min() == 200  # first panel placed under its title strip
    assert grid[:12, :30].max() > 0  # title text drawn
    with pytest.raises(ValueError):
        overview_image([])


def test_save_rgb_png_round_trip(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    path = save_rgb_png(tmp_path / "sub" / "red.png", rgb)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(back[..., ::-1], rgb)  # cv2 reads BGR
    assert [p.name for p in path.parent.iterdir()] == ["red.png"]
    with pytest.raises(ValueError):
        save_rgb_png(tmp_path / "x.png", rgb.astype(np.float32))
