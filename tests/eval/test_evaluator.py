"""evaluate_kitti2015 / evaluate_predictions / the constant baseline / evaluate_eigen."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from unittest import mock

import numpy as np
import pytest
import torch
from torch import nn

from raft_msf.data.calibration import write_calib_cam_to_cam
from raft_msf.data.kitti2015 import Kitti2015Dataset
from raft_msf.data.kitti_png import write_image
from raft_msf.eval.evaluator import (
    ConstantSceneFlowModel,
    evaluate_constant_baseline,
    evaluate_eigen,
    evaluate_kitti2015,
    evaluate_predictions,
    format_table,
    mean_gt_disparity_fraction,
    predict_scene_flow,
)
from raft_msf.eval.metrics import outlier_mask
from raft_msf.geometry import KITTI_BASELINE_M
from raft_msf.model import SceneFlowOutput
from raft_msf.model import frozen as frozen_module

from .conftest import TREE_W, tree_K

SYN_H, SYN_W = 64, 208


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    from raft_msf.data.synthetic import SyntheticConfig, make_synthetic

    out = tmp_path_factory.mktemp("syn")
    make_synthetic(out, SyntheticConfig(height=SYN_H, width=SYN_W, num_sequences=0, num_kitti2015_pairs=2,
                                        num_cars=2, num_static_boxes=1))
    return out / "kitti2015"


def _copy_gt_as_predictions(train_dir, pred_dir):
    for src, dst in (("disp_occ_0", "disp_0"), ("disp_occ_1", "disp_1"), ("flow_occ", "flow")):
        shutil.copytree(train_dir / src, pred_dir / dst)


# ---- predict_scene_flow mechanics ---------------------------------------------------------------


class _Recorder(nn.Module):
    """Constant disparity, scene flow (c, 0, 0); records the inputs it sees."""

    def __init__(self, c=1.0):
        super().__init__()
        self.c = c
        self.calls = []

    def forward(self, img1, img2, K, iters=None):
        self.calls.append((tuple(img1.shape), K.clone(), iters))
        b, _, h, w = img1.shape
        sf = img1.new_zeros(b, 3, h, w)
        sf[:, 0] = self.c
        return SceneFlowOutput(disp=[img1.new_full((b, 1, h, w), 0.1)], sf=[sf], flow=[sf[:, :2]])


def test_predict_resizes_scales_K_flips_and_negates_sf_x():
    model = _Recorder(c=2.0)
    img = torch.rand(1, 3, 20, 40)
    K = torch.tensor([[[50.0, 0, 19.5], [0, 50.0, 9.5], [0, 0, 1]]])
    disp, sf = predict_scene_flow(model, img, img, K, size=(16, 32), iters=4, flip_postprocess=True)
    assert [c[0] for c in model.calls] == [(1, 3, 16, 32)] * 2
    assert model.calls[0][2] == 4
    K_s = model.calls[0][1]
    assert torch.allclose(K_s[0, 0], torch.tensor([40.0, 0.0, 19.5 * 32 / 40]))
    assert torch.allclose(K_s[0, 1], torch.tensor([0.0, 40.0, 9.5 * 16 / 20]))
    assert float(model.calls[1][1][0, 0, 2]) == pytest.approx(31 - 19.5 * 32 / 40)  # flipped c_x = W - 1 - c_x
    assert torch.allclose(disp, torch.full_like(disp, 0.1))
    # plain prediction +2, flipped-back prediction -2: the left edge takes the flipped one, the
    # right edge the plain one, the middle their average (0).
    assert float(sf[0, 0, 0, 0]) == pytest.approx(-2.0)
    assert float(sf[0, 0, 0, -1]) == pytest.approx(2.0)
    assert float(sf[0, 0, 0, 16]) == pytest.approx(0.0, abs=1e-6)
    model.calls.clear()
    predict_scene_flow(model, img, img, K, size=(16, 32), flip_postprocess=False)
    assert len(model.calls) == 1


# ---- end to end on the synthetic world ----------------------------------------------------------


def test_end_to_end_tiny_model_writes_json_csv_and_error_maps(synthetic_root, tmp_path, capsys):
    from tests.model._builders import tiny_model

    ds = Kitti2015Dataset(synthetic_root)
    model = tiny_model(iters=2)
    model.train()
    res = evaluate_kitti2015(
        model, ds, size=(SYN_H // 2, SYN_W // 2), progress=True, json_path=tmp_path / "r.json",
        per_image_csv=tmp_path / "per_image.csv", error_map_dir=tmp_path / "maps", error_map_indices=[1],
        print_table=True,
    )
    assert model.training  # mode restored
    m = res["metrics"]
    assert m["num_images"] == 2
    expected, num_valid = _scores_by_hand(model.eval(), ds, (SYN_H // 2, SYN_W // 2))
    model.train()
    for k, value in expected.items():
        # the evaluator runs the frozen snapshot, the hand-made scores the plain model: a pixel at an
        # outlier threshold may fall either way (one pixel of the smallest count)
        assert m[k] == pytest.approx(value, abs=100.0 / num_valid[k] + 1e-9 if k.split("-")[-1] != "EPE" else 1e-4), k
    on_disk = json.loads((tmp_path / "r.json").read_text())
    assert on_disk["metrics"]["D1-all"] == pytest.approx(m["D1-all"])
    assert on_disk["protocol"]["iters"] == 2 and on_disk["protocol"]["flip_postprocess"] is True
    rows = list(csv.DictReader((tmp_path / "per_image.csv").open()))
    assert [r["name"] for r in rows] == ["000000", "000001"]
    assert sorted(p.name for p in (tmp_path / "maps").iterdir()) == [
        "000001_d1_error.png", "000001_d2_error.png", "000001_fl_error.png", "000001_sf_error.png"
    ]
    out = capsys.readouterr().out
    assert "SF" in out and "D1" in out and "abs_rel" in out
    # Only the forward direction is scored: one direction gives the same numbers.
    calls = []
    real = frozen_module.optimize
    with mock.patch.object(frozen_module, "optimize", lambda m, *a, **kw: calls.append(kw) or real(m, *a, **kw)):
        res1 = evaluate_kitti2015(model, ds, size=(SYN_H // 2, SYN_W // 2), progress=False, bidirectional=False)
    assert calls == [{"image_size": (SYN_H // 2, SYN_W // 2), "batch_size": 1}]  # packed for the network size
    assert res1["metrics"]["SF-all"] == pytest.approx(m["SF-all"])
    assert res1["metrics"]["Fl-EPE"] == pytest.approx(m["Fl-EPE"], rel=1e-4)


def _scores_by_hand(model, dataset, size, flip_postprocess=True):
    """D1/D2/Fl/SF outliers (all, noc, fg) and Fl-EPE of ``model`` on ``dataset``, written out from the
    KITTI rules (REFERENCE.md §7.1-7.2) in float64 numpy: the network-resolution disparity and scene
    flow of predict_scene_flow, resized to the GT size (bilinear, align_corners=True); with the
    original K, Z = clamp(f_x 0.54 / d, 1e-3, 80), the point Z K^-1 p moved by the scene flow and
    projected (flow), D2 = f_x 0.54 / (Z + s_z); an outlier errs by more than 3 px and 5 % of the GT;
    counts pooled over the dataset. Returns (scores, valid-pixel count per score)."""
    counts, epe = {}, [0.0, 0]

    def add(name, outlier, valid):
        c = counts.setdefault(name, [0, 0])
        c[0] += int((outlier & valid).sum())
        c[1] += int(valid.sum())

    for s in dataset:
        img1, img2 = s.images_float()
        disp, sf = predict_scene_flow(model, img1, img2, s.K[None], size=size, flip_postprocess=flip_postprocess,
                                      bidirectional=False)
        h, w = s.height, s.width
        up = torch.nn.functional.interpolate(torch.cat([disp, sf], 1).double(), size=(h, w), mode="bilinear",
                                             align_corners=True)[0].numpy()
        d1 = up[0] * w
        fx, fy, cx, cy = (float(v) for v in (s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2]))
        z = np.clip(fx * KITTI_BASELINE_M / d1, 1e-3, 80.0)
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        x, y = (u - cx) * z / fx + up[1], (v - cy) * z / fy + up[2]
        z2 = z + up[3]
        flow = np.stack([fx * x / np.maximum(z2, 1e-3) + cx - u, fy * y / np.maximum(z2, 1e-3) + cy - v], -1)
        d2 = fx * KITTI_BASELINE_M / np.where(np.abs(z2) < 1e-3, 1e-3, z2)

        def outliers(err, mag):
            return (err > 3.0) & (err > 0.05 * mag)

        gt, gv = s.gt, s.gt_valid
        o1 = outliers(np.abs(d1 - gt["disp_occ_0"]), gt["disp_occ_0"])
        o2 = outliers(np.abs(d2 - gt["disp_occ_1"]), gt["disp_occ_1"])
        flow_err = np.linalg.norm(flow - gt["flow_occ"], axis=-1)
        of = outliers(flow_err, np.linalg.norm(gt["flow_occ"], axis=-1))
        both = gv["disp_occ_0"] & gv["disp_occ_1"] & gv["flow_occ"]
        fg = s.obj_map > 0
        add("D1-all", o1, gv["disp_occ_0"])
        add("D2-all", o2, gv["disp_occ_1"])
        add("Fl-all", of, gv["flow_occ"])
        add("SF-all", o1 | o2 | of, both)
        add("D1-noc", o1, gv["disp_noc_0"])
        add("SF-fg", o1 | o2 | of, both & fg)
        epe[0] += float(flow_err[gv["flow_occ"]].sum())
        epe[1] += int(gv["flow_occ"].sum())
    scores = {k: 100.0 * n / d for k, (n, d) in counts.items()}
    scores["Fl-EPE"] = epe[0] / epe[1]
    num_valid = {k: d for k, (_, d) in counts.items()}
    num_valid["Fl-EPE"] = epe[1]
    return scores, num_valid


class _Oracle(nn.Module):
    """Returns the synthetic GT disparity (width fraction) and scene flow of the image it is given."""

    def __init__(self, root, names):
        super().__init__()
        self.table = {}
        ds = Kitti2015Dataset(root)
        for s in ds:
            tr = ds.dir
            depth = np.load(tr / "depth_gt" / f"{s.name}.npy")
            sf = np.load(tr / "sf_gt" / f"{s.name}.npy")
            fx = float(s.K[0, 0])
            disp = fx * KITTI_BASELINE_M / (depth * s.width)
            self.table[self._key(s.image1.float()[None] / 255.0)] = (
                torch.from_numpy(disp).float()[None, None], torch.from_numpy(sf).float().permute(2, 0, 1)[None])

    @staticmethod
    def _key(img):
        return hashlib.sha1((img * 255).round().to(torch.uint8).numpy().tobytes()).hexdigest()

    def forward(self, img1, img2, K, iters=None):
        disp, sf = self.table[self._key(img1)]
        return SceneFlowOutput(disp=[disp], sf=[sf], flow=[sf[:, :2]])


class _NoisyOracle(_Oracle):
    """The oracle's disparity and scene flow with smooth seeded errors: disparity up to +-5 px (kept
    positive), scene flow up to +-0.4 m per component, so that part of every map is an outlier."""

    def forward(self, img1, img2, K, iters=None):
        out = super().forward(img1, img2, K, iters)
        disp, sf = out.disp[-1], out.sf[-1]
        g = torch.Generator().manual_seed(int(self._key(img1)[:8], 16))
        noise = torch.nn.functional.interpolate(torch.rand(1, 4, 4, 8, generator=g) * 2 - 1, size=disp.shape[-2:],
                                                mode="bilinear", align_corners=True)
        disp = (disp + 5.0 / disp.shape[-1] * noise[:, :1]).clamp_min(0.1 / disp.shape[-1])
        sf = sf + 0.4 * noise[:, 1:]
        return SceneFlowOutput(disp=[disp], sf=[sf], flow=[sf[:, :2]])


def test_scores_of_a_noisy_oracle_match_the_kitti_rules_written_out(synthetic_root):
    """Outlier rates well inside (0, 100) %: each is the count of the KITTI rules computed by hand."""
    noisy = _NoisyOracle(synthetic_root, None)
    ds = Kitti2015Dataset(synthetic_root)
    m = evaluate_kitti2015(noisy, ds, size=None, flip_postprocess=False, progress=False)["metrics"]
    expected, num_valid = _scores_by_hand(noisy, ds, None, flip_postprocess=False)
    for k, value in expected.items():
        if k != "Fl-EPE":
            assert 1.0 < value < 99.0, (k, value)  # a score that a wrong mask, threshold or formula moves
        assert m[k] == pytest.approx(value, abs=100.0 / num_valid[k] + 1e-9 if k != "Fl-EPE" else 1e-4), k


def test_oracle_scene_flow_scores_near_zero(synthetic_root):
    """Exact disparity + scene flow at GT resolution: the geometry chain (flow and D2 from the ORIGINAL K) is right."""
    oracle = _Oracle(synthetic_root, None)
    res = evaluate_kitti2015(oracle, Kitti2015Dataset(synthetic_root), size=None, flip_postprocess=False, progress=False)
    m = res["metrics"]
    assert m["D1-all"] == 0.0
    assert m["D2-all"] < 0.5 and m["Fl-all"] < 0.5 and m["SF-all"] < 1.0
    assert m["Fl-EPE"] < 0.05 and m["abs_rel"] < 1e-3


# ---- constant baseline --------------------------------------------------------------------------


def test_constant_baseline_matches_a_direct_count(kitti_tree):
    root, gt = kitti_tree
    ds = Kitti2015Dataset(root)
    res = evaluate_constant_baseline(ds, 0.5, size=None, progress=False)
    m = res["metrics"]
    d1_out = d1_n = fl_out = fl_n = 0
    for rec in gt.values():
        v = rec["v_disp_occ_0"]
        g = rec["disp_occ_0"][v]
        d1_out += int(outlier_mask(np.abs(12.0 - g), g).sum())  # 0.5 * W = 12 px
        d1_n += int(v.sum())
        vf = rec["v_flow_occ"]
        fl_out += int((np.linalg.norm(rec["flow_occ"][vf], axis=-1) > 3).sum())  # zero flow: |gt| > 3 px
        fl_n += int(vf.sum())
    assert m["D1-all"] == pytest.approx(100.0 * d1_out / d1_n)
    assert m["Fl-all"] == pytest.approx(100.0 * fl_out / fl_n)
    assert res["protocol"]["disp_fraction"] == 0.5
    assert "constant baseline" in format_table(res)


def test_constant_baseline_default_is_the_mean_gt_fraction(kitti_tree):
    root, gt = kitti_tree
    ds = Kitti2015Dataset(root)
    expected = np.concatenate([r["disp_occ_0"][r["v_disp_occ_0"]] for r in gt.values()]).mean() / TREE_W
    assert mean_gt_disparity_fraction(ds) == pytest.approx(expected)
    res = evaluate_constant_baseline(ds, size=None, progress=False)
    assert res["protocol"]["disp_fraction"] == pytest.approx(expected)
    with pytest.raises(ValueError, match="disp_fraction"):
        ConstantSceneFlowModel(0.0)


# ---- scoring prediction folders -----------------------------------------------------------------


def test_gt_copied_as_predictions_scores_zero(kitti_tree, tmp_path):
    root, _ = kitti_tree
    pred = tmp_path / "pred"
    _copy_gt_as_predictions(root / "training", pred)
    with pytest.warns(UserWarning, match="invalid"):
        res = evaluate_predictions(pred, root, progress=False, json_path=tmp_path / "p.json")
    m = res["metrics"]
    pct = [k for k in m if k.split("-")[0] in ("D1", "D2", "Fl", "SF") and "EPE" not in k]
    assert len(pct) == 24  # 4 metrics x (all, bg, fg, noc, noc-bg, noc-fg)
    for k in pct + ["D1-EPE", "D2-EPE", "Fl-EPE", "abs_rel", "sq_rel", "rmse"]:
        assert m[k] == 0.0, k
    assert m["a1"] == 1.0
    assert json.loads((tmp_path / "p.json").read_text())["metrics"]["SF-all"] == 0.0


def test_missing_prediction_files_are_listed(kitti_tree, tmp_path):
    root, _ = kitti_tree
    pred = tmp_path / "pred"
    _copy_gt_as_predictions(root / "training", pred)
    (pred / "disp_1" / "000001_10.png").unlink()
    (pred / "flow" / "000000_10.png").unlink()
    with pytest.raises(FileNotFoundError) as info:
        evaluate_predictions(pred, root, progress=False)
    msg = str(info.value)
    assert "2 prediction file(s) missing" in msg
    assert "disp_1/000001_10.png" in msg.replace("\\", "/") and "flow/000000_10.png" in msg.replace("\\", "/")


def test_prediction_size_mismatch_is_reported(kitti_tree, tmp_path):
    from raft_msf.data.kitti_png import write_disparity_png

    root, _ = kitti_tree
    pred = tmp_path / "pred"
    _copy_gt_as_predictions(root / "training", pred)
    write_disparity_png(pred / "disp_0" / "000000_10.png", np.ones((8, 8)))
    with pytest.raises(ValueError, match=r"disp_0.*size 8x8 does not match the ground truth 24x16"):
        evaluate_predictions(pred, root, progress=False)


# ---- Eigen --------------------------------------------------------------------------------------


def _eigen_tree(root, frames=(0, 1), h=16, w=24, velodyne=False, seed=0):
    rng = np.random.default_rng(seed)
    date, drive = "2011_09_26", "2011_09_26_drive_0002_sync"
    K = tree_K(h, w)
    write_calib_cam_to_cam(root / date / "calib_cam_to_cam.txt", K, K, 0.54, (w, h))
    for f in frames:
        write_image(root / date / drive / "image_02" / "data" / f"{f:010d}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return date, drive, K


def test_eigen_depth_with_npy_ground_truth(tmp_path):
    h, w = 16, 24
    date, drive, K = _eigen_tree(tmp_path, frames=(0, 1, 2), h=h, w=w)
    frac = 0.25
    z = K[0, 0] * KITTI_BASELINE_M / (frac * w)  # the constant model's depth
    gt_dir = tmp_path / date / drive / "projected_depth" / "data"
    gt_dir.mkdir(parents=True)
    g0 = np.zeros((h, w), np.float32)
    g0[3:6, 4:9] = z  # exact
    g2 = np.zeros((h, w), np.float32)
    g2[8:, :] = 2 * z  # prediction is half: abs_rel 0.5
    g2[0, 0] = 95.0  # beyond 80 m: ignored
    np.save(gt_dir / "0000000000.npy", g0)
    np.save(gt_dir / "0000000002.npy", g2)  # last frame: the pair uses id - 1
    split = tmp_path / "eigen_test.txt"
    split.write_text(f"{date}/{drive}/image_02/data/0000000000.jpg\n{date}/{drive}/image_02/data/0000000002.jpg")
    res = evaluate_eigen(ConstantSceneFlowModel(frac), tmp_path, split, size=None, progress=False,
                         json_path=tmp_path / "e.json", per_image_csv=tmp_path / "e.csv")
    m = res["metrics"]
    assert m["num_images"] == 2
    assert m["abs_rel"] == pytest.approx((0.0 + 0.5) / 2, rel=1e-5)
    assert m["a1"] == pytest.approx(0.5)
    assert (tmp_path / "e.json").is_file() and len((tmp_path / "e.csv").read_text().splitlines()) == 3


def test_eigen_depth_from_velodyne(tmp_path):
    h, w = 16, 24
    date, drive, K = _eigen_tree(tmp_path, frames=(0, 1), h=h, w=w)
    # calib_velo_to_cam: velodyne (x fwd, y left, z up) -> camera.
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    (tmp_path / date / "calib_velo_to_cam.txt").write_text(
        "calib_time: x\nR: " + " ".join(str(float(x)) for x in R.ravel()) + "\nT: 0 0 0\n")
    z = K[0, 0] * KITTI_BASELINE_M / (0.25 * w)
    pts = np.array([[z, 0.0, 0.0, 1.0], [z, 0.1, 0.05, 1.0], [-5.0, 0.0, 0.0, 1.0]], np.float32)
    velo = tmp_path / date / drive / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    pts.tofile(velo / "0000000000.bin")
    res = evaluate_eigen(ConstantSceneFlowModel(0.25), tmp_path, [f"{date}/{drive}/image_02/data/0000000000.png"],
                         size=None, progress=False)
    assert res["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(FileNotFoundError, match="no Eigen ground truth"):
        evaluate_eigen(ConstantSceneFlowModel(0.25), tmp_path, [f"{date}/{drive}/image_02/data/0000000000.png"],
                       size=None, progress=False, gt="npy")


def test_predictions_without_calibration_score_outliers_and_skip_only_depth(tmp_path, capsys):
    from raft_msf.cli import main

    from .conftest import make_kitti_tree

    root = tmp_path / "kitti"
    make_kitti_tree(root, calib=False)  # 24 px wide: no calib file and no KITTI 2015 intrinsics for the width
    pred = tmp_path / "pred"
    _copy_gt_as_predictions(root / "training", pred)
    with pytest.warns(UserWarning, match=r"depth metrics skipped for 2 of 2 frames .*D1, D2, Fl and SF need none"):
        res = evaluate_predictions(pred, root, progress=False, json_path=tmp_path / "p.json")
    m = res["metrics"]
    for k in ("D1-all", "D2-all", "Fl-all", "SF-all", "SF-noc-fg", "Fl-EPE"):
        assert m[k] == 0.0, k
    assert not any(k in m for k in ("abs_rel", "sq_rel", "rmse", "a1"))
    assert res["frames_without_intrinsics"] == ["000000", "000001"]
    assert json.loads((tmp_path / "p.json").read_text())["metrics"]["SF-all"] == 0.0
    # the command line scores them too (exit code 0, the outlier table printed)
    with pytest.warns(UserWarning, match="depth metrics skipped"):
        assert main(["eval", "--predictions", str(pred), "--root", str(root)]) == 0
    assert "SF" in capsys.readouterr().out


def test_malformed_calibration_is_still_an_error_when_scoring_predictions(tmp_path):
    from .conftest import make_kitti_tree

    root = tmp_path / "kitti"
    make_kitti_tree(root, calib=True)
    (root / "training" / "calib_cam_to_cam" / "000000.txt").write_text("P_rect_02: 1 2 3\n")
    pred = tmp_path / "pred"
    _copy_gt_as_predictions(root / "training", pred)
    with pytest.raises(ValueError, match="malformed calibration file"):
        evaluate_predictions(pred, root, progress=False)
