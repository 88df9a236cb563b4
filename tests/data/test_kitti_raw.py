"""KittiRawDataset on a tiny hand-written raw tree (24x40 images, 3 frames per drive)."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import torch

from raft_msf.data.calibration import write_calib_cam_to_cam
from raft_msf.data.kitti_raw import KittiRawDataset
from raft_msf.data.loader import collate_samples, make_train_loader, set_loader_epoch

H, W = 24, 40
D1 = "2011_09_26_drive_0001_sync"  # png
D2 = "2011_09_28_drive_0002_sync"  # jpg
K_LEFT = np.array([[50.0, 0.0, 19.5], [0.0, 50.0, 11.0], [0.0, 0.0, 1.0]])
K_RIGHT = np.array([[50.0, 0.0, 17.25], [0.0, 50.0, 11.0], [0.0, 0.0, 1.0]])


def _image(cam: int, frame: int, date_index: int) -> np.ndarray:
    rng = np.random.default_rng(100 * date_index + 10 * cam + frame)
    return rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)


@pytest.fixture
def raw_tree(tmp_path):
    root = tmp_path / "raw"
    images = {}
    for date_index, (drive, ext) in enumerate([(D1, "png"), (D2, "jpg")]):
        date = drive[:10]
        for cam in (2, 3):
            d = root / date / drive / f"image_0{cam}" / "data"
            d.mkdir(parents=True)
            for frame in range(3):
                rgb = _image(cam, frame, date_index)
                images[(drive, cam, frame)] = rgb
                assert cv2.imwrite(str(d / f"{frame:010d}.{ext}"), rgb[:, :, ::-1])
        K_r = K_RIGHT.copy()
        K_r[0, 2] += date_index  # dates have different calibrations
        write_calib_cam_to_cam(root / date / "calib_cam_to_cam.txt", K_LEFT, K_r, 0.54, (W, H))
    split = tmp_path / "split.txt"
    split.write_text(
        f"{D1} 0000000000\n{D1} 0000000001\n{D1} 0000000002\n{D2} 0000000000\n{D2} 0000000001\n"
    )  # D1 2 has no frame 3: dropped
    return root, split, images


def _make(raw_tree, **kw):
    root, split, _ = raw_tree
    kw.setdefault("crop_size", (16, 32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return KittiRawDataset(root, split, **kw)


def _as_uint8(t: torch.Tensor) -> np.ndarray:
    return (t.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)


def test_length_shapes_and_drop_warning(raw_tree):
    root, split, _ = raw_tree
    with pytest.warns(UserWarning, match=r"dropped 1 of 5 pairs.*0000000003"):
        ds = KittiRawDataset(root, split, crop_size=(16, 32))
    assert len(ds) == 4 and ds.num_dropped == 1
    item = ds[0]
    for key in ("l1", "l2", "r1", "r2"):
        assert item[key].shape == (3, 16, 32) and item[key].dtype == torch.float32
        assert 0.0 <= float(item[key].min()) and float(item[key].max()) <= 1.0
    for key in ("K_l", "K_r"):
        assert item[key].shape == (3, 3) and item[key].dtype == torch.float32
    assert item["name"] == f"{D1} 0000000000"
    assert int(item["index"]) == 0
    assert item["input_size"].tolist() == [H, W]
    jpg_item = ds[3]
    assert jpg_item["name"] == f"{D2} 0000000001" and jpg_item["l1"].shape == (3, 16, 32)


def test_crop_content_and_intrinsics(raw_tree):
    images = raw_tree[2]
    ds = _make(raw_tree, flip_prob=0.0, seed=5)
    offsets = set()
    for idx in range(2):
        for epoch in range(4):
            item = ds[(idx, epoch)]
            x0, y0 = item["crop_offset"].tolist()
            offsets.add((x0, y0))
            assert 0 <= x0 <= W - 32 and 0 <= y0 <= H - 16
            assert not bool(item["flipped"])
            for key, cam, frame in (("l1", 2, idx), ("l2", 2, idx + 1), ("r1", 3, idx), ("r2", 3, idx + 1)):
                expected = images[(D1, cam, frame)][y0 : y0 + 16, x0 : x0 + 32]
                np.testing.assert_array_equal(_as_uint8(item[key]), expected)
            np.testing.assert_allclose(item["K_l"][0, 2].item(), 19.5 - x0)
            np.testing.assert_allclose(item["K_l"][1, 2].item(), 11.0 - y0)
            np.testing.assert_allclose(item["K_r"][0, 2].item(), 17.25 - x0)
            np.testing.assert_allclose(item["K_l"][0, 0].item(), 50.0)
    assert len(offsets) > 1  # the crop moves


def test_no_crop_keeps_full_image_and_calibration_per_date(raw_tree):
    ds = _make(raw_tree, crop_size=None, flip_prob=0.0)
    item = ds[0]
    assert item["l1"].shape == (3, H, W)
    np.testing.assert_allclose(item["K_l"].numpy(), K_LEFT, atol=1e-6)
    np.testing.assert_allclose(item["K_r"].numpy(), K_RIGHT, atol=1e-6)
    np.testing.assert_allclose(ds[2]["K_r"][0, 2].item(), K_RIGHT[0, 2] + 1.0, atol=1e-6)  # 2011_09_28


def test_flip_swaps_views_and_mirrors_intrinsics(raw_tree):
    images = raw_tree[2]
    ds = _make(raw_tree, flip_prob=1.0, seed=1)
    ds_plain = _make(raw_tree, flip_prob=0.0, seed=1)
    for idx in range(2):
        item, plain = ds[idx], ds_plain[idx]
        assert bool(item["flipped"])
        x0, y0 = item["crop_offset"].tolist()
        assert [x0, y0] == plain["crop_offset"].tolist()  # flip draw does not change the crop
        crop = lambda a: a[y0 : y0 + 16, x0 : x0 + 32]  # noqa: E731
        np.testing.assert_array_equal(_as_uint8(item["l1"]), crop(images[(D1, 3, idx)])[:, ::-1])
        np.testing.assert_array_equal(_as_uint8(item["l2"]), crop(images[(D1, 3, idx + 1)])[:, ::-1])
        np.testing.assert_array_equal(_as_uint8(item["r1"]), crop(images[(D1, 2, idx)])[:, ::-1])
        np.testing.assert_array_equal(_as_uint8(item["r2"]), crop(images[(D1, 2, idx + 1)])[:, ::-1])
        # c_x of the flipped left = W-1-c_x of the (cropped) right, and vice versa
        assert item["K_l"][0, 2].item() == pytest.approx(31 - plain["K_r"][0, 2].item())
        assert item["K_r"][0, 2].item() == pytest.approx(31 - plain["K_l"][0, 2].item())
        assert item["K_l"][1, 2].item() == pytest.approx(plain["K_r"][1, 2].item())


def test_flip_convention_release(raw_tree):
    """The release's dataset flip (kitti_raw_monosf.py: k[0, 2] = ww - k[0, 2]); images and crop unchanged."""
    ds = _make(raw_tree, flip_prob=1.0, seed=1, flip_convention="release")
    ds_pixel = _make(raw_tree, flip_prob=1.0, seed=1)
    ds_plain = _make(raw_tree, flip_prob=0.0, seed=1)
    assert ds_pixel.flip_convention == "pixel" and "flip_convention='release'" in repr(ds)
    for idx in range(2):
        item, pixel, plain = ds[idx], ds_pixel[idx], ds_plain[idx]
        for key in ("l1", "l2", "r1", "r2", "crop_offset"):
            assert torch.equal(item[key], pixel[key])
        assert item["K_l"][0, 2].item() == pytest.approx(32 - plain["K_r"][0, 2].item())
        assert item["K_r"][0, 2].item() == pytest.approx(32 - plain["K_l"][0, 2].item())
        assert torch.equal(item["K_l"][1:], plain["K_r"][1:]) and item["K_l"][0, 0] == plain["K_r"][0, 0]
    with pytest.raises(ValueError, match="flip_convention must be one of pixel, release"):
        _make(raw_tree, flip_convention="ww")


def test_deterministic_by_seed_epoch_index(raw_tree):
    a = _make(raw_tree, seed=7)
    b = _make(raw_tree, seed=7)

    def draw(ds, epoch):
        out = []
        for i in range(len(ds)):
            it = ds[(i, epoch)]
            out.append((tuple(it["crop_offset"].tolist()), bool(it["flipped"])))
        return out

    assert draw(a, 0) == draw(b, 0)
    b.set_epoch(3)
    assert [(tuple(b[i]["crop_offset"].tolist()), bool(b[i]["flipped"])) for i in range(len(b))] == draw(a, 3)
    torch.testing.assert_close(a[(1, 2)]["l1"], b[(1, 2)]["l1"])
    epochs = {tuple(draw(a, e)) for e in range(6)}
    assert len(epochs) > 1
    other_seed = _make(raw_tree, seed=8)
    assert any(draw(other_seed, e) != draw(a, e) for e in range(3))


def test_missing_file_after_construction_names_path(raw_tree):
    root = raw_tree[0]
    ds = _make(raw_tree)
    path = root / D1[:10] / D1 / "image_03" / "data" / "0000000001.png"
    path.unlink()
    with pytest.raises(FileNotFoundError) as info:
        ds[0]
    assert str(path) in str(info.value)


def test_corrupt_file_names_path(raw_tree):
    root = raw_tree[0]
    ds = _make(raw_tree)
    path = root / D1[:10] / D1 / "image_02" / "data" / "0000000000.png"
    path.write_bytes(b"not a png at all")
    with pytest.raises((ValueError, OSError)) as info:
        ds[0]
    assert str(path) in str(info.value)


def test_skip_mode_warns_and_returns_next_sample(raw_tree):
    root = raw_tree[0]
    ds = _make(raw_tree, on_error="skip", seed=2)
    reference = _make(raw_tree, seed=2)[(1, 0)]
    path = root / D1[:10] / D1 / "image_02" / "data" / "0000000000.png"
    path.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="0000000000.png"):
        item = ds[(0, 0)]
    assert int(item["index"]) == 1 and item["name"] == f"{D1} 0000000001"
    torch.testing.assert_close(item["l1"], reference["l1"])  # the replacement's own draw
    assert item["crop_offset"].tolist() == reference["crop_offset"].tolist()


def test_image_ext_selection(raw_tree):
    root, split, _ = raw_tree
    with pytest.warns(UserWarning, match="dropped 3 of 5"):
        ds = KittiRawDataset(root, split, image_ext="jpg", crop_size=(16, 32))
    assert len(ds) == 2 and all(p.drive == D2 for p, _ in ds.samples)
    assert all(str(p).endswith(".jpg") for _, paths in ds.samples for p in paths)
    with pytest.raises(ValueError, match="image_ext"):
        KittiRawDataset(root, split, image_ext="bmp")


def test_crop_larger_than_image_is_a_clear_error(raw_tree):
    ds = _make(raw_tree, crop_size=(25, 40), on_error="skip")
    with pytest.raises(ValueError, match=r"24x40.*crop_size 25x40"):
        ds[0]


def test_missing_calibration_and_empty_split(raw_tree, tmp_path):
    root, split, _ = raw_tree
    calib = root / D1[:10] / "calib_cam_to_cam.txt"
    calib.unlink()
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam.txt"):
        _make(raw_tree)
    empty = tmp_path / "none.txt"
    empty.write_text("2011_09_30_drive_0016_sync 0000000000\n")
    with pytest.raises(ValueError, match=r"none of the 1 pairs"):
        KittiRawDataset(root, empty)


def test_pairs_given_as_sequence(raw_tree):
    root = raw_tree[0]
    ds = KittiRawDataset(root, [(D1, "0000000001")], crop_size=None, flip_prob=0.0)
    assert len(ds) == 1 and ds[0]["name"] == f"{D1} 0000000001"
    with pytest.raises(IndexError):
        ds[1]


# ---------------------------------------------------------------------------------------- loader


def _epoch_batches(loader, epoch):
    set_loader_epoch(loader, epoch)
    return [b for b in loader]


def _summary(batches):
    return [(b["name"], b["crop_offset"].tolist(), b["flipped"].tolist()) for b in batches]


def test_loader_batches_same_for_0_and_2_workers_and_epochs_change(raw_tree):
    ds = _make(raw_tree, seed=3)
    loader0 = make_train_loader(ds, batch_size=2, num_workers=0, seed=9)
    e0 = _epoch_batches(loader0, 0)
    assert len(e0) == 2
    batch = e0[0]
    assert batch["l1"].shape == (2, 3, 16, 32) and batch["K_l"].shape == (2, 3, 3)
    assert isinstance(batch["name"], list) and batch["index"].shape == (2,)
    assert not loader0.pin_memory or torch.cuda.is_available()
    e1 = _epoch_batches(loader0, 1)
    e0_again = _epoch_batches(loader0, 0)
    assert _summary(e0) == _summary(e0_again)
    assert _summary(e0) != _summary(e1)

    ds_w = _make(raw_tree, seed=3)
    loader2 = make_train_loader(ds_w, batch_size=2, num_workers=2, seed=9)
    assert loader2.persistent_workers
    w0 = _epoch_batches(loader2, 0)
    w1 = _epoch_batches(loader2, 1)  # persistent workers still get the new epoch (in the index)
    assert _summary(w0) == _summary(e0) and _summary(w1) == _summary(e1)
    torch.testing.assert_close(w1[1]["r2"], e1[1]["r2"])


def test_loader_distributed_shards_and_drop_last(raw_tree):
    ds = _make(raw_tree)
    names = []
    for rank in range(2):
        loader = make_train_loader(ds, batch_size=1, num_workers=0, seed=0, distributed=True, num_replicas=2, rank=rank)
        set_loader_epoch(loader, 0)
        names.append([n for b in loader for n in b["name"]])
    assert len(names[0]) == len(names[1]) == 2 and not set(names[0]) & set(names[1])
    with pytest.raises(ValueError, match="batch_size"):
        make_train_loader(ds, batch_size=5, num_workers=0, seed=0)
    loader = make_train_loader(ds, batch_size=3, num_workers=0, seed=0, drop_last=True)
    assert len(list(loader)) == 1


def test_collate_mismatched_shapes_names_field():
    a = {"l1": torch.zeros(3, 4, 5), "name": "a"}
    b = {"l1": torch.zeros(3, 4, 6), "name": "b"}
    with pytest.raises(ValueError, match=r"'l1'.*'a'.*'b'"):
        collate_samples([a, b])
    out = collate_samples([a, {"l1": torch.ones(3, 4, 5), "name": "c"}])
    assert out["l1"].shape == (2, 3, 4, 5) and out["name"] == ["a", "c"]


def test_synthetic_tree_end_to_end(tmp_path):
    """make_synthetic's raw tree -> split generation -> dataset -> loader -> augmentation."""
    from raft_msf.data.augmentation import SceneFlowAugmentation
    from raft_msf.data.splits import generate_kitti_split, read_pair_list
    from raft_msf.data.synthetic import SyntheticConfig, make_synthetic

    cfg = SyntheticConfig(height=16, width=40, num_sequences=1, frames_per_sequence=3, num_kitti2015_pairs=0,
                          num_cars=1, num_static_boxes=1, supersample=1, write_gt_npy=False)
    make_synthetic(tmp_path / "syn", cfg)
    raw = tmp_path / "syn" / "raw"
    train, _ = generate_kitti_split(raw, tmp_path / "kitti_train.txt")
    assert train == read_pair_list(raw / "train_files.txt")
    ds = KittiRawDataset(raw, tmp_path / "kitti_train.txt", crop_size=(12, 32), seed=1)
    loader = make_train_loader(ds, batch_size=2, num_workers=0, seed=0)
    set_loader_epoch(loader, 0)
    batch = next(iter(loader))
    out = SceneFlowAugmentation(output_size=(8, 16))(batch, generator=torch.Generator().manual_seed(0))
    assert out["l1"].shape == (2, 3, 8, 16) and out["K_l"].shape == (2, 3, 3)
    assert bool(torch.isfinite(out["K_r"]).all()) and float(out["l1"].std()) > 0.01
