"""Synthetic KITTI-format world: layout, exact GT (checked photometrically and geometrically), determinism."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from raft_msf import geometry
from raft_msf.data.calibration import baseline_from_calib, image_size_from_calib, intrinsics_from_calib, read_calib_cam_to_cam
from raft_msf.data.kitti_png import read_disparity_png, read_flow_png, read_image
from raft_msf.data.synthetic import SyntheticConfig, make_scene, make_synthetic, render_frame, render_gt, synthetic_intrinsics
from raft_msf.ops import bilinear_sample

H, W = 64, 208
CONFIG = SyntheticConfig(height=H, width=W, num_sequences=2, frames_per_sequence=3, num_kitti2015_pairs=3, num_cars=3, seed=7)
NAMES = [f"{i:06d}" for i in range(CONFIG.num_kitti2015_pairs)]
DATE = CONFIG.raw_date


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    summary = make_synthetic(out, CONFIG)
    return out, summary


def _train(out: Path) -> Path:
    return out / "kitti2015" / "training"


def _load_pair(out: Path, name: str) -> dict:
    t = _train(out)
    pair = {f"im{cam}_{tag}": read_image(t / f"image_{cam}" / f"{name}_{tag}.png").astype(np.float32)
            for cam in ("2", "3") for tag in ("10", "11")}
    for key in ("disp_occ_0", "disp_noc_0", "disp_occ_1", "disp_noc_1"):
        pair[key] = read_disparity_png(t / key / f"{name}_10.png")
    for key in ("flow_occ", "flow_noc"):
        pair[key] = read_flow_png(t / key / f"{name}_10.png")
    pair["depth"] = np.load(t / "depth_gt" / f"{name}.npy")
    pair["sf"] = np.load(t / "sf_gt" / f"{name}.npy")
    pair["K"] = intrinsics_from_calib(read_calib_cam_to_cam(t / "calib_cam_to_cam" / f"{name}.txt"))
    return pair


def _warp(image: np.ndarray, x: np.ndarray, y: np.ndarray):
    """Sample an HxWx3 image at pixel positions (x, y) with the package's bilinear sampler."""
    img = torch.from_numpy(image).permute(2, 0, 1)[None]
    coords = torch.from_numpy(np.stack([x, y])[None].astype(np.float32))
    samples, mask = bilinear_sample(img, coords)
    return samples[0].permute(1, 2, 0).numpy(), mask[0, 0].numpy() > 0


def _median_error(reference, image, x, y, mask):
    warped, inside = _warp(image, x, y)
    m = mask & inside
    return float(np.median(np.abs(warped - reference)[m].mean(axis=1))), float(m.mean())


GRID_V, GRID_U = np.mgrid[0:H, 0:W].astype(np.float32)

# ------------------------------------------------------------------------------------ layout


def test_layout_is_kitti(dataset):
    out, summary = dataset
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    expected = ["synthetic_config.json", f"raw/{DATE}/calib_cam_to_cam.txt", "raw/train_files.txt"]
    drives = [f"{DATE}_drive_{s:04d}_sync" for s in (1, 2)]
    for drive in drives:
        for cam in ("image_02", "image_03"):
            expected += [f"raw/{DATE}/{drive}/{cam}/data/{f:010d}.png" for f in range(CONFIG.frames_per_sequence)]
    for name in NAMES:
        expected += [f"kitti2015/training/image_{c}/{name}_{t}.png" for c in "23" for t in ("10", "11")]
        expected += [f"kitti2015/training/{d}/{name}_10.png" for d in
                     ("disp_occ_0", "disp_noc_0", "disp_occ_1", "disp_noc_1", "flow_occ", "flow_noc", "obj_map")]
        expected += [f"kitti2015/training/calib_cam_to_cam/{name}.txt", f"kitti2015/training/depth_gt/{name}.npy",
                     f"kitti2015/training/sf_gt/{name}.npy"]
    assert files == sorted(expected)
    split = (out / "raw" / "train_files.txt").read_text()
    assert split == "".join(f"{d} {f:010d}\n" for d in drives for f in range(CONFIG.frames_per_sequence - 1))
    assert summary["raw_drives"] == drives and summary["train_pairs"] == 4 and summary["kitti2015_pairs"] == 3
    assert json.loads((out / "synthetic_config.json").read_text()) == dataclasses.asdict(CONFIG)


def test_file_formats_and_calibration(dataset):
    import cv2

    out, _ = dataset
    t = _train(out)
    image = read_image(t / "image_2" / "000000_10.png")
    assert image.shape == (H, W, 3) and image.dtype == np.uint8 and image.std() > 10
    disp = cv2.imread(str(t / "disp_occ_0" / "000000_10.png"), cv2.IMREAD_UNCHANGED)
    assert disp.dtype == np.uint16 and disp.shape == (H, W)
    flow = cv2.imread(str(t / "flow_occ" / "000000_10.png"), cv2.IMREAD_UNCHANGED)
    assert flow.dtype == np.uint16 and flow.shape == (H, W, 3)
    obj = cv2.imread(str(t / "obj_map" / "000000_10.png"), cv2.IMREAD_UNCHANGED)
    assert obj.dtype == np.uint8 and obj.shape == (H, W)
    for path in (out / "raw" / DATE / "calib_cam_to_cam.txt", t / "calib_cam_to_cam" / "000002.txt"):
        calib = read_calib_cam_to_cam(path)
        np.testing.assert_allclose(intrinsics_from_calib(calib), synthetic_intrinsics(H, W), rtol=0, atol=0)
        assert baseline_from_calib(calib) == pytest.approx(geometry.KITTI_BASELINE_M, rel=1e-12)
        assert image_size_from_calib(calib) == (W, H)
    # KITTI size gives KITTI 2011_09_26 intrinsics exactly; other sizes scale f and c.
    np.testing.assert_allclose(synthetic_intrinsics(375, 1242), [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]],
                               rtol=1e-12)
    assert synthetic_intrinsics(H, W)[0, 0] == pytest.approx(721.5377 * W / 1242, rel=1e-12)


# ------------------------------------------------------------------------------------ ground truth


@pytest.mark.parametrize("name", NAMES)
def test_stereo_warp_by_gt_disparity_reconstructs_left(dataset, name):
    p = _load_pair(dataset[0], name)
    disp, occ = p["disp_occ_0"]
    _, noc = p["disp_noc_0"]
    assert occ.all() and 0.8 < noc.mean() < 1.0  # occlusions exist, most pixels are visible
    err, coverage = _median_error(p["im2_10"], p["im3_10"], GRID_U - disp, GRID_V, noc)
    assert coverage > 0.8
    assert err < 1.0, f"median |I_left - warp(I_right, d_gt)| = {err:.2f} grey levels"
    # The exact GT is a sharp minimum: 3 % more or less disparity is clearly worse (measured ~1.5x).
    for scale in (0.97, 1.03):
        worse, _ = _median_error(p["im2_10"], p["im3_10"], GRID_U - scale * disp, GRID_V, noc)
        assert worse > 1.2 * err, f"disparity x{scale}: {worse:.3f} vs exact {err:.3f}"


@pytest.mark.parametrize("name", NAMES)
def test_flow_warp_by_gt_flow_reconstructs_frame_t(dataset, name):
    p = _load_pair(dataset[0], name)
    flow, occ = p["flow_occ"]
    _, noc = p["flow_noc"]
    assert occ.mean() > 0.99 and 0.4 < noc.mean() < 1.0 and not np.any(noc & ~occ)
    x, y = GRID_U + flow[..., 0], GRID_V + flow[..., 1]
    err, coverage = _median_error(p["im2_10"], p["im2_11"], x, y, noc)
    assert err < 1.0, f"median |I_t - warp(I_t+1, flow_gt)| = {err:.2f} grey levels"
    # Sharp minimum (measured ~2.5x): a quarter pixel off in x or y, or 5 % more or less flow.
    for dx, dy, scale in ((0.25, 0, 1), (-0.25, 0, 1), (0, 0.25, 1), (0, -0.25, 1), (0, 0, 0.95), (0, 0, 1.05)):
        worse, _ = _median_error(p["im2_10"], p["im2_11"], GRID_U + scale * flow[..., 0] + dx,
                                 GRID_V + scale * flow[..., 1] + dy, noc)
        assert worse > 1.5 * err, f"flow x{scale} + ({dx}, {dy}): {worse:.3f} vs exact {err:.3f}"
    # D2 photometrically: the moved point seen by the right camera of t+1 at (u' - d2, v').
    d2, occ1 = p["disp_occ_1"]
    _, noc1 = p["disp_noc_1"]
    assert not np.any(noc1 & ~noc) and not np.any(noc1 & ~occ1)
    err_r, _ = _median_error(p["im2_10"], p["im3_11"], x - d2, y, noc1)
    assert err_r < 1.0
    for scale in (0.97, 1.03):
        worse, _ = _median_error(p["im2_10"], p["im3_11"], x - scale * d2, y, noc1)
        assert worse > 1.1 * err_r, f"D2 x{scale}: {worse:.3f} vs exact {err_r:.3f}"


@pytest.mark.parametrize("name", NAMES)
def test_d1_d2_flow_consistent_with_depth_and_scene_flow(dataset, name):
    p = _load_pair(dataset[0], name)
    K, depth, sf = p["K"], p["depth"].astype(np.float64), p["sf"].astype(np.float64)
    fx, b = K[0, 0], geometry.KITTI_BASELINE_M
    assert depth.min() > 1.0 and depth.max() <= geometry.MAX_DEPTH_M
    disp0, _ = p["disp_occ_0"]
    np.testing.assert_allclose(disp0, fx * b / depth, atol=1 / 512 + 1e-4)
    assert disp0.max() < geometry.MAX_DISP_FRACTION * W
    # Project P + sf: the GT flow target and the D2 disparity.
    P = depth[..., None] * np.stack([(GRID_U - K[0, 2]) / fx, (GRID_V - K[1, 2]) / K[1, 1], np.ones_like(GRID_U)], -1)
    P1 = P + sf
    u1 = fx * P1[..., 0] / P1[..., 2] + K[0, 2]
    v1 = K[1, 1] * P1[..., 1] / P1[..., 2] + K[1, 2]
    flow, valid = p["flow_occ"]
    np.testing.assert_allclose(flow[valid], np.stack([u1 - GRID_U, v1 - GRID_V], -1)[valid], atol=1 / 128 + 2e-3)
    d2, valid2 = p["disp_occ_1"]
    np.testing.assert_allclose(d2[valid2], (fx * b / P1[..., 2])[valid2], atol=1 / 512 + 1e-4)
    # The same through the package's geometry (width-normalised disparity, torch).
    Kt = torch.from_numpy(K)[None]
    disp_n = torch.from_numpy(fx * b / (depth * W))[None, None]
    sft = torch.from_numpy(sf).permute(2, 0, 1)[None]
    flow_t = geometry.scene_flow_to_optical_flow(disp_n, sft, Kt)[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(flow_t[valid], flow[valid], atol=1 / 128 + 2e-3)
    d2_t, _ = geometry.disp_after_scene_flow(disp_n, sft, Kt)
    np.testing.assert_allclose(d2_t[0, 0].numpy()[valid2], d2[valid2], atol=1 / 512 + 1e-4)


def test_scene_flow_is_ego_motion_plus_object_motion():
    """Static pixels move rigidly with the inverse ego-motion; car k adds R_t+1^T v_k."""
    scene = make_scene(CONFIG, "kitti2015", 0)
    gt = render_gt(scene, 0)
    R0, c0 = scene.camera(0)
    R1, c1 = scene.camera(1)
    K = scene.K
    P = gt["depth"][..., None].astype(np.float64) * np.stack(
        [(GRID_U - K[0, 2]) / K[0, 0], (GRID_V - K[1, 2]) / K[1, 1], np.ones_like(GRID_U)], -1)
    static = ((P @ R0.T + c0) - c1) @ R1  # P in the t+1 camera frame if it did not move
    residual = gt["sf"] - (static - P)
    obj = gt["obj_map"]
    assert np.abs(residual[obj == 0]).max() < 1e-4
    cars = [bx for bx in scene.boxes if bx.obj_id > 0]
    assert {int(k) for k in np.unique(obj)} - {0} <= {bx.obj_id for bx in cars} and obj.max() > 0
    for car in cars:
        if np.any(obj == car.obj_id):
            np.testing.assert_allclose(residual[obj == car.obj_id], np.broadcast_to(R1.T @ car.velocity, (int(np.sum(obj == car.obj_id)), 3)), atol=1e-4)
            assert np.linalg.norm(car.velocity) > 0


# ------------------------------------------------------------------------------------ determinism, separation


def test_deterministic_from_seed(dataset, tmp_path):
    out, _ = dataset
    second = tmp_path / "again"
    make_synthetic(second, CONFIG)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
    for rel in files:
        assert (out / rel).read_bytes() == (second / rel).read_bytes(), f"{rel} differs between two runs"
    other = render_frame(make_scene(dataclasses.replace(CONFIG, seed=8), "kitti2015", 0), 0, supersample=1)
    assert not np.array_equal(other, render_frame(make_scene(CONFIG, "kitti2015", 0), 0, supersample=1))


def test_raw_drives_are_not_kitti2015_scenes(dataset):
    out, _ = dataset
    raw = [read_image(p) for p in sorted((out / "raw").rglob("*.png"))]
    k15 = [read_image(p) for p in sorted((_train(out) / "image_2").glob("*.png"))]
    for a in raw:
        for b in k15:
            assert np.abs(a.astype(int) - b).mean() > 5
    raw_scene = make_scene(CONFIG, "raw", 0)
    k15_scene = make_scene(CONFIG, "kitti2015", 0)
    assert raw_scene.seed_key != k15_scene.seed_key
    assert raw_scene.planes[1].offset != k15_scene.planes[1].offset


def test_raw_sequence_is_consistent_video(dataset):
    """Consecutive raw frames follow the same scene: frame 1 warped by the GT of its scene gives frame 0."""
    out, _ = dataset
    scene = make_scene(CONFIG, "raw", 0)
    gt = render_gt(scene, 0)
    drive = out / "raw" / DATE / f"{DATE}_drive_0001_sync"
    im0 = read_image(drive / "image_02" / "data" / "0000000000.png").astype(np.float32)
    im1 = read_image(drive / "image_02" / "data" / "0000000001.png").astype(np.float32)
    err, _ = _median_error(im0, im1, GRID_U + gt["flow"][..., 0], GRID_V + gt["flow"][..., 1], gt["valid_flow_noc"])
    assert err < 1.0


def test_noise_and_exposure_options():
    scene = make_scene(CONFIG, "kitti2015", 1)
    clean = render_frame(scene, 0, supersample=1).astype(np.float32)
    rng = np.random.default_rng(0)
    noisy = render_frame(scene, 0, supersample=1, noise_std=4.0, exposure_gain=1.1, rng=rng).astype(np.float32)
    inner = (clean > 20) & (clean < 200)
    assert np.median(noisy[inner] / clean[inner]) == pytest.approx(1.1, abs=0.02)
    assert 2.0 < np.std((noisy - 1.1 * clean)[inner]) < 6.0
    with pytest.raises(ValueError, match="rng"):
        render_frame(scene, 0, supersample=1, noise_std=1.0)


# ------------------------------------------------------------------------------------ configuration


def test_config_fields_are_cli_friendly_and_validated(dataset, tmp_path):
    for f in dataclasses.fields(SyntheticConfig):
        assert f.type in ("int", "float", "str", "bool", int, float, str, bool), f"{f.name}: {f.type}"
    with pytest.raises(ValueError, match="height and width"):
        SyntheticConfig(height=4)
    with pytest.raises(ValueError, match="far wall"):
        SyntheticConfig(frames_per_sequence=60)
    with pytest.raises(ValueError, match="raw_image_format"):
        SyntheticConfig(raw_image_format="bmp")
    with pytest.raises(ValueError, match="frames_per_sequence"):
        SyntheticConfig(frames_per_sequence=1)
    with pytest.raises(ValueError, match="different configuration"):
        make_synthetic(dataset[0], dataclasses.replace(CONFIG, seed=8))
    (tmp_path / "stuff.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        make_synthetic(tmp_path, CONFIG)
    with pytest.raises(TypeError, match="SyntheticConfig"):
        make_synthetic("/nonexistent-never-written", {"height": 64})
    with pytest.raises(ValueError, match="frame"):
        render_gt(make_scene(CONFIG, "kitti2015", 0), 1)
    with pytest.raises(ValueError, match="kind"):
        make_scene(CONFIG, "eval", 0)
