import numpy as np
import pytest
import torch

from raft_msf import geometry
from raft_msf.inference import Prediction, flip_back, flip_postprocess, predict

from ._builders import tiny_model

H, W = 40, 104  # original size; the network runs at SIZE
SIZE = (32, 64)


def _images(h=H, w=W, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3)).astype(np.float64)
    yy, xx = np.meshgrid(np.linspace(0, small.shape[0] - 1, h), np.linspace(0, small.shape[1] - 1, w), indexing="ij")
    img = small[yy.round().astype(int), xx.round().astype(int)]
    img1 = img.astype(np.uint8)
    img2 = np.roll(img1, 2, axis=1)
    return img1, img2


def _K(h=H, w=W):
    f = 721.5 * w / 1242.0
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=np.float64)


def test_shapes_units_and_consistency():
    model = tiny_model().train()
    img1, img2 = _images()
    K = _K()
    pred = predict(model, img1, img2, K, size=SIZE)
    assert model.training  # mode restored
    assert isinstance(pred, Prediction)
    assert pred.disparity_px.shape == pred.depth_m.shape == pred.disparity.shape == (H, W)
    assert pred.optical_flow_px.shape == (H, W, 2) and pred.scene_flow_m.shape == (H, W, 3)
    for arr in (pred.disparity_px, pred.depth_m, pred.optical_flow_px, pred.scene_flow_m):
        assert arr.dtype == np.float32 and np.isfinite(arr).all()
    np.testing.assert_allclose(pred.disparity_px, pred.disparity * W, rtol=1e-6)
    assert (pred.disparity_px > 0).all() and (pred.disparity_px < 0.3 * W).all()
    depth = np.clip(K[0, 0] * 0.54 / pred.disparity_px, 1e-3, 80.0)
    np.testing.assert_allclose(pred.depth_m, depth, rtol=1e-4)
    Kt = torch.from_numpy(K).float()[None]
    flow = geometry.scene_flow_to_optical_flow(torch.from_numpy(pred.disparity)[None, None],
                                               torch.from_numpy(pred.scene_flow_m).permute(2, 0, 1)[None], Kt)
    np.testing.assert_allclose(pred.optical_flow_px, flow[0].permute(1, 2, 0).numpy(), rtol=1e-3, atol=1e-3)


def test_matches_direct_model_call_at_network_size():
    model = tiny_model().eval()
    img1, img2 = _images(*SIZE)
    K = _K(*SIZE)
    pred = predict(model, img1, img2, K, size=SIZE)
    x1 = torch.from_numpy(img1).permute(2, 0, 1)[None].float() / 255
    x2 = torch.from_numpy(img2).permute(2, 0, 1)[None].float() / 255
    out = model(x1, x2, torch.from_numpy(K).float()[None])
    np.testing.assert_allclose(pred.disparity, out.disp[-1][0, 0].detach().numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pred.scene_flow_m, out.sf[-1][0].permute(1, 2, 0).detach().numpy(), rtol=1e-5, atol=1e-6)


def test_batched_tensors_and_flip_postprocess():
    model = tiny_model()
    img1, img2 = _images()
    t1 = torch.from_numpy(img1).permute(2, 0, 1).float() / 255
    t2 = torch.from_numpy(img2).permute(2, 0, 1).float() / 255
    single = predict(model, t1, t2, _K(), size=SIZE)
    assert single.scene_flow_m.shape == (H, W, 3)
    batched = predict(model, torch.stack([t1, t1]), torch.stack([t2, t2]), _K(), size=SIZE)
    assert batched.disparity_px.shape == (2, H, W) and batched.optical_flow_px.shape == (2, H, W, 2)
    np.testing.assert_allclose(batched.disparity_px[1], single.disparity_px, rtol=1e-4, atol=1e-4)
    pp = predict(model, img1, img2, _K(), size=SIZE, flip_postprocess=True)
    assert pp.depth_m.shape == (H, W) and np.isfinite(pp.scene_flow_m).all()
    assert not np.allclose(pp.disparity, single.disparity)


def test_baseline_rescales_metric_outputs():
    model = tiny_model()
    img1, img2 = _images()
    a = predict(model, img1, img2, _K(), size=SIZE)
    b = predict(model, img1, img2, _K(), size=SIZE, baseline=1.08)
    np.testing.assert_allclose(b.scene_flow_m, 2 * a.scene_flow_m, rtol=1e-5, atol=1e-6)
    unclamped = a.depth_m < 39
    np.testing.assert_allclose(b.depth_m[unclamped], 2 * a.depth_m[unclamped], rtol=1e-4)
    np.testing.assert_allclose(b.disparity_px, a.disparity_px)
    np.testing.assert_allclose(b.optical_flow_px[unclamped], a.optical_flow_px[unclamped], rtol=1e-3, atol=1e-3)


def test_bad_inputs():
    model = tiny_model()
    img1, img2 = _images()
    K = _K()
    with pytest.raises(ValueError, match="image1 and image2 must have the same size"):
        predict(model, img1, img2[:, :-8], K, size=SIZE)
    with pytest.raises(ValueError, match="image1 .*grayscale"):
        predict(model, img1[..., 0], img2, K, size=SIZE)
    with pytest.raises(ValueError, match="image2 .*uint16"):
        predict(model, img1, img2.astype(np.uint16) * 256, K, size=SIZE)
    with pytest.raises(ValueError, match="image1 tensor values must be in"):
        predict(model, torch.full((3, H, W), 255.0), torch.rand(3, H, W), K, size=SIZE)
    bad = K.copy()
    bad[0, 0] = 0.0
    with pytest.raises(ValueError, match="K must have positive focal"):
        predict(model, img1, img2, bad, size=SIZE)
    with pytest.raises(ValueError, match=r"K must be 3x3"):
        predict(model, img1, img2, K[:2], size=SIZE)
    with pytest.raises(ValueError, match="size must be"):
        predict(model, img1, img2, K, size=(30, 64))
    with pytest.raises(ValueError, match="baseline"):
        predict(model, img1, img2, K, size=SIZE, baseline=0.0)


def test_flip_postprocess_blend():
    w = 100
    l = torch.zeros(1, 1, 2, w)
    r = torch.ones(1, 1, 2, w)
    out = flip_postprocess(l, r)
    assert torch.all(out[..., :5] == 1.0)  # leftmost 5 %: the flipped prediction
    assert torch.all(out[..., -5:] == 0.0)  # rightmost 5 %: the plain one
    torch.testing.assert_close(out[..., 20:80], torch.full_like(out[..., 20:80], 0.5))
    assert torch.all(out[..., 1:] <= out[..., :-1] + 1e-6)  # monotone ramps
    # equal inputs pass through
    x = torch.rand(2, 3, 4, w)
    torch.testing.assert_close(flip_postprocess(x, x), x)
    with pytest.raises(ValueError, match="same shape"):
        flip_postprocess(x, x[..., :-1])


def test_flip_back():
    disp = torch.arange(4.0).view(1, 1, 1, 4)
    sf = torch.stack([torch.arange(4.0), 10 + torch.arange(4.0), 20 + torch.arange(4.0)]).view(1, 3, 1, 4)
    d, s = flip_back(disp, sf)
    assert d.flatten().tolist() == [3, 2, 1, 0]
    assert s[0, 0, 0].tolist() == [-3, -2, -1, -0]
    assert s[0, 1, 0].tolist() == [13, 12, 11, 10]
