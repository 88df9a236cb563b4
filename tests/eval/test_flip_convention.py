"""``flip_convention`` of the flip post-processing in predict, the evaluators and the submission writer.

The release's evaluation (augmentations.py ``Augmentation_Resize_Only``) resizes to 256x832, scales K
and gives the flipped pass ``k_flip[:, 0, 2] = W - k[:, 0, 2]`` at the network width; raft_msf's default
is W - 1 - c_x. A recording model stands in for RAFT-MSF: the test reads the intrinsics each pass got.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from raft_msf.data.calibration import write_calib_cam_to_cam
from raft_msf.data.kitti2015 import Kitti2015Dataset
from raft_msf.data.kitti_png import write_image
from raft_msf.eval.evaluator import evaluate_eigen, evaluate_kitti2015, predict_scene_flow
from raft_msf.eval.submission import write_submission
from raft_msf.inference import predict

from .conftest import TREE_H, TREE_W, make_kitti_tree, tree_K

NET = (8, 16)  # network size: K is scaled from the tree's 16x24 to it, then flipped at width 16


class _Recorder(nn.Module):
    """The RAFTMSF call interface; remembers the K of every call (one row per batch element)."""

    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(0.01))
        self.config = SimpleNamespace(baseline=0.54)
        self.K_seen = []

    def _out(self, img):
        disp = 0.05 + self.gain * img.mean(1, keepdim=True)
        return SimpleNamespace(disp=[disp], sf=[self.gain * img])

    def forward(self, img1, img2, K, *, iters=None, final_only=False):
        self.K_seen.append(K.detach().clone())
        return self._out(img1)

    def forward_bidirectional(self, img1, img2, K, K2=None, *, iters=None, final_only=False):
        self.K_seen.append(K.detach().clone())
        return self._out(img1), self._out(img2)


def _net_K(K_orig, h, w):
    """The original K scaled to the network size (plain multiplication, the evaluation's convention)."""
    K = torch.as_tensor(K_orig, dtype=torch.float32).clone()
    K[0] *= NET[1] / w
    K[1] *= NET[0] / h
    return K


def _flipped(K_net, mirror):
    out = K_net.clone()
    out[0, 2] = mirror - K_net[0, 2]
    return out


CASES = [({}, NET[1] - 1), ({"flip_convention": "pixel"}, NET[1] - 1), ({"flip_convention": "release"}, NET[1])]


@pytest.mark.parametrize("kwargs, mirror", CASES)
def test_predict(kwargs, mirror):
    model = _Recorder()
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(3, TREE_H, TREE_W, generator=g), torch.rand(3, TREE_H, TREE_W, generator=g)
    K = tree_K()
    predict(model, img1, img2, K, size=NET, flip_postprocess=True, **kwargs)
    (seen,) = model.K_seen  # plain and flipped pair in one batch
    K_net = _net_K(K, TREE_H, TREE_W)
    torch.testing.assert_close(seen[0], K_net)
    torch.testing.assert_close(seen[1], _flipped(K_net, mirror))


@pytest.mark.parametrize("kwargs, mirror", CASES)
def test_predict_scene_flow(kwargs, mirror):
    model = _Recorder()
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(1, 3, TREE_H, TREE_W, generator=g), torch.rand(1, 3, TREE_H, TREE_W, generator=g)
    K = torch.from_numpy(tree_K()).float()
    predict_scene_flow(model, img1, img2, K, size=NET, iters=1, **kwargs)
    plain, flipped = model.K_seen
    K_net = _net_K(K, TREE_H, TREE_W)
    torch.testing.assert_close(plain[0], K_net)
    torch.testing.assert_close(flipped[0], _flipped(K_net, mirror))


def test_the_convention_changes_the_result():
    """A model that reads c_x: the release's flipped K moves the post-processed disparity."""

    class ReadsCx(_Recorder):
        def _out_k(self, img, K):
            disp = 0.01 * K[:, 0, 2].view(-1, 1, 1, 1).expand(-1, 1, *img.shape[-2:])
            return SimpleNamespace(disp=[disp], sf=[torch.zeros_like(img)])

        def forward(self, img1, img2, K, *, iters=None, final_only=False):
            return self._out_k(img1, K)

    model = ReadsCx()
    img = torch.rand(1, 3, TREE_H, TREE_W, generator=torch.Generator().manual_seed(0))
    K = torch.from_numpy(tree_K()).float()
    pixel, _ = predict_scene_flow(model, img, img, K, size=NET, bidirectional=False)
    release, _ = predict_scene_flow(model, img, img, K, size=NET, bidirectional=False, flip_convention="release")
    # the flipped pass's c_x is one pixel larger: where it weighs in, the blend is up to 0.01 larger
    assert 0 < float((release - pixel).max()) <= 0.01 + 1e-7


def test_evaluate_kitti2015_records_and_uses_the_convention(tmp_path):
    root = tmp_path / "kitti"
    make_kitti_tree(root, ("000000",))
    model = _Recorder()
    res = evaluate_kitti2015(model, Kitti2015Dataset(root, "training"), size=NET, iters=1, progress=False,
                             flip_convention="release")
    assert res["protocol"]["flip_convention"] == "release"
    K_net = _net_K(tree_K(), TREE_H, TREE_W)
    torch.testing.assert_close(model.K_seen[-1][0], _flipped(K_net, NET[1]))
    default = evaluate_kitti2015(_Recorder(), Kitti2015Dataset(root, "training"), size=NET, iters=1, progress=False)
    assert default["protocol"]["flip_convention"] == "pixel"
    with pytest.raises(ValueError, match="flip_convention must be one of pixel, release"):
        evaluate_kitti2015(model, Kitti2015Dataset(root, "training"), size=NET, progress=False, flip_convention="W")


def test_write_submission_uses_the_convention(tmp_path):
    root = tmp_path / "kitti"
    make_kitti_tree(root, ("000000",), split="testing")
    model = _Recorder()
    write_submission(model, root, tmp_path / "sub", size=NET, iters=1, progress=False, flip_convention="release")
    K_net = _net_K(tree_K(), TREE_H, TREE_W)
    torch.testing.assert_close(model.K_seen[-1][0], _flipped(K_net, NET[1]))
    with pytest.raises(ValueError, match="flip_convention"):
        write_submission(model, root, tmp_path / "sub2", size=NET, progress=False, flip_convention="W")


def test_evaluate_eigen_uses_the_convention(tmp_path):
    h, w = TREE_H, TREE_W
    date, drive = "2011_09_26", "2011_09_26_drive_0002_sync"
    K = tree_K(h, w)
    write_calib_cam_to_cam(tmp_path / date / "calib_cam_to_cam.txt", K, K, 0.54, (w, h))
    rng = np.random.default_rng(0)
    for f in (0, 1):
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        write_image(tmp_path / date / drive / "image_02" / "data" / f"{f:010d}.png", image)
    gt_dir = tmp_path / date / drive / "projected_depth" / "data"
    gt_dir.mkdir(parents=True)
    np.save(gt_dir / "0000000000.npy", np.full((h, w), 10.0, np.float32))
    split = tmp_path / "eigen_test.txt"
    split.write_text(f"{date}/{drive}/image_02/data/0000000000.jpg\n")
    model = _Recorder()
    res = evaluate_eigen(model, tmp_path, split, size=NET, iters=1, progress=False, flip_convention="release")
    assert res["protocol"]["flip_convention"] == "release"
    plain, flipped = model.K_seen
    K_net = _net_K(K, h, w)
    torch.testing.assert_close(plain[0], K_net)
    torch.testing.assert_close(flipped[0], _flipped(K_net, NET[1]))
