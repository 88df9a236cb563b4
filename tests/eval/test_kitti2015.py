"""The KITTI 2015 reader: codecs, layout variants, intrinsics, clear errors."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch

from raft_msf.data.calibration import KITTI_2015_INTRINSICS_BY_WIDTH
from raft_msf.data.kitti2015 import Kitti2015Dataset, Kitti2015Error

from .conftest import TREE_H, TREE_W, make_kitti_tree, tree_K


def test_reads_images_gt_and_calibration(kitti_tree):
    root, gt = kitti_tree
    ds = Kitti2015Dataset(root, "training", load_right=True)
    assert len(ds) == 2 and ds.names == ["000000", "000001"]
    s = ds[1]
    assert s.name == "000001"
    assert s.image1.shape == (3, TREE_H, TREE_W) and s.image1.dtype == torch.uint8
    assert s.image2_right is not None and s.image2_right.shape == s.image1.shape
    assert s.K.shape == (3, 3)
    np.testing.assert_allclose(s.K.numpy(), tree_K(), rtol=1e-6)
    ref = gt["000001"]
    for key in ("disp_occ_0", "disp_occ_1", "flow_occ"):
        v = ref["v_" + key]
        np.testing.assert_array_equal(s.gt_valid[key], v)
        np.testing.assert_array_equal(s.gt[key][v], ref[key][v].astype(np.float32))
    for key in ("disp_noc_0", "disp_noc_1", "flow_noc"):
        np.testing.assert_array_equal(s.gt_valid[key], ref["v_" + key])
    np.testing.assert_array_equal(s.obj_map, ref["obj_map"])
    assert s.has_gt and s.has_noc
    img1, img2 = s.images_float()
    assert img1.shape == (1, 3, TREE_H, TREE_W) and float(img1.max()) <= 1.0


@pytest.mark.parametrize("sub", ["", "data_scene_flow", "training"])
def test_root_layout_variants(tmp_path, sub):
    base = tmp_path / "r"
    target = base / sub if sub and sub != "training" else base
    make_kitti_tree(target, ("000003",), noc=False, obj=False)
    root = base / "training" if sub == "training" else base
    ds = Kitti2015Dataset(root)
    assert ds.names == ["000003"] and ds.gt_keys == ["disp_occ_0", "disp_occ_1", "flow_occ"]
    s = ds[0]
    assert s.obj_map is None and not s.has_noc


def test_width_table_when_no_calibration(tmp_path):
    make_kitti_tree(tmp_path, ("000000",), h=4, w=1242, calib=False, noc=False, obj=False)
    ds = Kitti2015Dataset(tmp_path)
    np.testing.assert_allclose(ds[0].K.numpy(), KITTI_2015_INTRINSICS_BY_WIDTH[1242], rtol=1e-6)
    with pytest.raises(Kitti2015Error, match="calibration file not found"):
        Kitti2015Dataset(tmp_path, intrinsics="calib")[0]


def test_unknown_width_without_calibration_is_explained(tmp_path):
    make_kitti_tree(tmp_path, ("000000",), calib=False)
    with pytest.raises(Kitti2015Error, match=r"000000.*image width 24"):
        Kitti2015Dataset(tmp_path)[0]


def test_indices_and_unknown_frames(kitti_tree):
    root, _ = kitti_tree
    assert Kitti2015Dataset(root, indices=[1]).names == ["000001"]
    with pytest.raises(Kitti2015Error, match="000007"):
        Kitti2015Dataset(root, indices=[7])


def test_testing_split_has_no_gt(tmp_path):
    make_kitti_tree(tmp_path, ("000000",), split="testing")
    ds = Kitti2015Dataset(tmp_path, "testing")
    s = ds[0]
    assert s.gt == {} and not s.has_gt


def test_missing_gt_file_names_it(kitti_tree):
    root, _ = kitti_tree
    victim = root / "training" / "disp_occ_1" / "000001_10.png"
    victim.unlink()
    ds = Kitti2015Dataset(root)
    ds[0]
    with pytest.raises(Kitti2015Error, match=r"missing ground-truth file .*disp_occ_1[/\\]000001_10\.png"):
        ds[1]


def test_missing_gt_folder_is_reported(kitti_tree):
    root, _ = kitti_tree
    shutil.rmtree(root / "training" / "flow_occ")
    with pytest.raises(Kitti2015Error, match=r"missing ground-truth folder .*flow_occ"):
        Kitti2015Dataset(root)
    assert len(Kitti2015Dataset(root, load_gt=False)) == 2


def test_malformed_gt_files_name_them(kitti_tree):
    root, _ = kitti_tree
    eight_bit = root / "training" / "disp_occ_0" / "000000_10.png"
    cv2.imwrite(str(eight_bit), np.zeros((TREE_H, TREE_W), np.uint8))
    with pytest.raises(Kitti2015Error, match=r"malformed ground-truth file .*disp_occ_0[/\\]000000_10\.png.*uint16"):
        Kitti2015Dataset(root)[0]
    garbage = root / "training" / "flow_occ" / "000001_10.png"
    garbage.write_bytes(b"not a png")
    with pytest.raises(Kitti2015Error, match=r"malformed ground-truth file .*flow_occ[/\\]000001_10\.png"):
        Kitti2015Dataset(root)[1]


def test_gt_size_mismatch_is_reported(kitti_tree):
    root, _ = kitti_tree
    cv2.imwrite(str(root / "training" / "disp_occ_1" / "000000_10.png"), np.ones((5, 7), np.uint16))
    with pytest.raises(Kitti2015Error, match=r"disp_occ_1.*size 7x5 does not match the image size 24x16"):
        Kitti2015Dataset(root)[0]


def test_missing_split_lists_the_folders_tried(tmp_path):
    with pytest.raises(Kitti2015Error, match="data_scene_flow"):
        Kitti2015Dataset(tmp_path)
