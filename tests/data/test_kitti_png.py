"""KITTI PNG codecs: exact round trips, the devkit's encodings and channel order, clear errors."""

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from raft_msf.data.kitti_png import (
    decode_disparity,
    decode_flow,
    encode_disparity,
    encode_flow,
    read_disparity_png,
    read_flow_png,
    read_image,
    write_disparity_png,
    write_flow_png,
    write_image,
)

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
shapes = st.tuples(st.integers(1, 7), st.integers(1, 9))


@SETTINGS
@given(codes=arrays(np.uint16, shapes))
def test_disparity_codes_round_trip_exactly(tmp_path, codes):
    path = tmp_path / "d.png"
    disp, valid = decode_disparity(codes)
    write_disparity_png(path, disp, valid)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), codes)
    disp2, valid2 = read_disparity_png(path)
    np.testing.assert_array_equal(disp2, disp)
    np.testing.assert_array_equal(valid2, codes > 0)
    assert disp2.dtype == np.float32 and valid2.dtype == bool


@SETTINGS
@given(disp=arrays(np.float64, shapes, elements=st.floats(0.0, 255.99)), rounding=st.sampled_from(["nearest", "truncate"]))
def test_disparity_float_quantisation(disp, rounding):
    valid = np.ones(disp.shape, dtype=bool)
    back, valid_back = decode_disparity(encode_disparity(disp, valid, rounding))
    assert valid_back.all()  # valid values never become invalid, even d == 0
    err = back - np.maximum(disp, 1 / 256)
    bound = 1 / 512 if rounding == "nearest" else 1 / 256
    assert np.all(np.abs(err) <= bound + 1e-6)
    if rounding == "truncate":
        assert np.all(err <= 1e-6)


def test_disparity_edge_cases(tmp_path):
    disp = np.array([[0.0, 1e-4, 300.0, np.nan, -2.0, 12.5]])
    codes = encode_disparity(disp, np.ones_like(disp, dtype=bool))
    assert codes.tolist() == [[1, 1, 65535, 0, 1, 3200]]  # tiny/negative clamp to 1/256, NaN invalid
    codes = encode_disparity(disp)  # valid=None: disp > 0 and finite
    assert codes.tolist() == [[0, 1, 65535, 0, 0, 3200]]
    codes = encode_disparity(disp, np.array([[1, 1, 1, 1, 1, 0]], dtype=bool))
    assert codes[0, 5] == 0
    assert encode_disparity(np.array([[1.0 / 512 + 1e-9]]), rounding="nearest")[0, 0] == 1
    assert encode_disparity(np.array([[255.0 / 256 + 0.003]]), rounding="truncate")[0, 0] == 255
    with pytest.raises(ValueError, match="HxW"):
        encode_disparity(np.zeros((2, 2, 1)))
    with pytest.raises(ValueError, match="shape"):
        encode_disparity(np.zeros((2, 2)), np.ones((2, 3), dtype=bool))
    with pytest.raises(ValueError, match="rounding"):
        encode_disparity(np.zeros((2, 2)), rounding="up")


@SETTINGS
@given(codes=arrays(np.uint16, st.tuples(st.integers(1, 6), st.integers(1, 8), st.just(3))))
def test_flow_codes_round_trip_exactly(tmp_path, codes):
    codes = codes.copy()
    codes[..., 2] = codes[..., 2] % 2
    codes[codes[..., 2] == 0] = 0  # the writer stores invalid pixels as (0, 0, 0)
    path = tmp_path / "f.png"
    flow, valid = decode_flow(codes)
    write_flow_png(path, flow, valid)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1], codes)
    flow2, valid2 = read_flow_png(path)
    np.testing.assert_array_equal(flow2, flow)
    np.testing.assert_array_equal(valid2, codes[..., 2] > 0)
    assert flow2.dtype == np.float32 and flow2.shape == codes.shape[:2] + (2,)


@SETTINGS
@given(flow=arrays(np.float64, st.tuples(st.integers(1, 6), st.integers(1, 8), st.just(2)), elements=st.floats(-511.9, 511.9)))
def test_flow_float_quantisation(flow):
    back, valid = decode_flow(encode_flow(flow))
    assert valid.all()
    assert np.all(np.abs(back - flow) <= 1 / 128 + 1e-6)


def test_flow_channel_order_clipping_and_invalid(tmp_path):
    flow = np.array([[[1.0, -2.0], [1000.0, -1000.0], [np.nan, 0.0], [3.0, 4.0]]])
    valid = np.array([[True, True, True, False]])
    path = tmp_path / "f.png"
    write_flow_png(path, flow, valid)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # BGR
    assert raw.dtype == np.uint16 and raw.shape == (1, 4, 3)
    assert raw[0, 0].tolist() == [1, 32768 - 128, 32768 + 64]  # B = valid, G = v, R = u
    assert raw[0, 1].tolist() == [1, 0, 65535]  # clipped
    assert raw[0, 2].tolist() == [0, 0, 0] and raw[0, 3].tolist() == [0, 0, 0]  # NaN / invalid
    back, ok = read_flow_png(path)
    assert ok.tolist() == [[True, True, False, False]]
    assert back[0, 0].tolist() == [1.0, -2.0] and back[0, 3].tolist() == [0.0, 0.0]


def test_reader_errors_name_file_and_expectation(tmp_path):
    missing = tmp_path / "nope.png"
    for reader in (read_disparity_png, read_flow_png, read_image):
        with pytest.raises(FileNotFoundError, match="nope.png"):
            reader(missing)
    gray8 = tmp_path / "gray8.png"
    cv2.imwrite(str(gray8), np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match=r"gray8\.png.*1-channel uint16.*got a 1-channel uint8"):
        read_disparity_png(gray8)
    with pytest.raises(ValueError, match=r"3-channel uint16.*got a 1-channel uint8"):
        read_flow_png(gray8)
    with pytest.raises(ValueError, match="grayscale"):
        read_image(gray8)
    rgb16 = tmp_path / "rgb16.png"
    cv2.imwrite(str(rgb16), np.zeros((4, 5, 3), np.uint16))
    with pytest.raises(ValueError, match=r"rgb16\.png.*got a 3-channel uint16"):
        read_disparity_png(rgb16)
    with pytest.raises(ValueError, match="8-bit.*uint16"):
        read_image(rgb16)
    four = tmp_path / "four.png"
    cv2.imwrite(str(four), np.zeros((4, 5, 4), np.uint16))
    with pytest.raises(ValueError, match="got a 4-channel uint16"):
        read_flow_png(four)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    for reader in (read_disparity_png, read_flow_png, read_image):
        with pytest.raises(ValueError, match="junk.png"):
            reader(junk)


def test_read_write_image_rgb(tmp_path):
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_image(tmp_path / "a.png", rgb)
    assert cv2.imread(str(tmp_path / "a.png"))[0, 0].tolist() == [0, 0, 200]  # stored BGR
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgb)
    write_image(tmp_path / "a.jpg", rgb)
    assert np.abs(read_image(tmp_path / "a.jpg").astype(int) - rgb).max() <= 3
    bgra = np.concatenate([rgb[..., ::-1], np.full((3, 4, 1), 7, np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "alpha.png"), bgra)
    np.testing.assert_array_equal(read_image(tmp_path / "alpha.png"), rgb)  # alpha dropped
    with pytest.raises(ValueError, match="uint8 HxWx3"):
        write_image(tmp_path / "b.png", rgb[..., 0])
