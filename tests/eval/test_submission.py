"""The KITTI 2015 submission writer: folders, codecs, zip, manifest check."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from raft_msf.data.kitti_png import read_disparity_png, read_flow_png
from raft_msf.eval.evaluator import ConstantSceneFlowModel, evaluate_constant_baseline, evaluate_predictions
from raft_msf.eval.submission import check_submission, expected_submission_files, write_submission

from .conftest import TREE_H, TREE_W, make_kitti_tree

NAMES = ["000000", "000001", "000002"]


def test_submission_folders_and_zip(tmp_path):
    make_kitti_tree(tmp_path / "kitti", NAMES, split="testing")
    out = tmp_path / "sub"
    info = write_submission(ConstantSceneFlowModel(0.5), tmp_path / "kitti", out, tmp_path / "sub.zip",
                            size=None, progress=False)
    assert info["num_pairs"] == 3
    expected = expected_submission_files(NAMES)
    assert info["files"] == expected and len(expected) == 9
    with zipfile.ZipFile(tmp_path / "sub.zip") as zf:
        assert sorted(zf.namelist()) == sorted(expected)
        assert zf.testzip() is None
    assert not list(tmp_path.glob(".sub.zip*"))  # no temporary left behind
    d0, v0 = read_disparity_png(out / "disp_0" / "000001_10.png")
    d1, v1 = read_disparity_png(out / "disp_1" / "000001_10.png")
    fl, vf = read_flow_png(out / "flow" / "000001_10.png")
    assert d0.shape == (TREE_H, TREE_W) and v0.all() and v1.all() and vf.all()
    np.testing.assert_allclose(d0, 0.5 * TREE_W)  # constant width fraction, at the original size
    np.testing.assert_allclose(d1, 0.5 * TREE_W, atol=1 / 256)  # no motion: D2 = D1
    np.testing.assert_allclose(fl, 0.0, atol=1 / 64)


def test_submission_with_tiny_model(tmp_path):
    from tests.model._builders import tiny_model

    make_kitti_tree(tmp_path / "kitti", NAMES[:1], split="testing")
    info = write_submission(tiny_model(iters=1), tmp_path / "kitti", tmp_path / "sub", size=None, progress=False)
    assert info["zip"] is None and len(info["files"]) == 3
    d, v = read_disparity_png(tmp_path / "sub" / "disp_1" / "000000_10.png")
    assert v.all() and np.isfinite(d).all()


def test_check_submission_lists_missing_files(tmp_path):
    make_kitti_tree(tmp_path / "kitti", NAMES[:2], split="testing")
    out = tmp_path / "sub"
    write_submission(ConstantSceneFlowModel(0.3), tmp_path / "kitti", out, size=None, progress=False)
    (out / "flow" / "000001_10.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"1 of 6 files missing: flow/000001_10\.png"):
        check_submission(out, NAMES[:2])


def test_training_submission_round_trips_through_evaluate_predictions(tmp_path):
    make_kitti_tree(tmp_path / "kitti", NAMES[:2])
    out = tmp_path / "sub"
    write_submission(ConstantSceneFlowModel(0.5), tmp_path / "kitti", out, split="training", size=None, progress=False)
    scored = evaluate_predictions(out, tmp_path / "kitti", progress=False)["metrics"]
    direct = evaluate_constant_baseline(tmp_path / "kitti", 0.5, size=None, progress=False)["metrics"]
    for k in ("D1-all", "D2-all", "Fl-all", "SF-all", "D1-noc-fg", "abs_rel"):
        assert scored[k] == pytest.approx(direct[k]), k
