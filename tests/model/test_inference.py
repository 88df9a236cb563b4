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


def _tensor(img):
    return torch.from_numpy(img).permute(2, 0, 1).float() / 255


def test_batched_tensors():
    model = tiny_model()
    img1, img2 = _images()
    other1, other2 = _images(seed=1)
    single = predict(model, _tensor(img1), _tensor(img2), _K(), size=SIZE)
    assert single.scene_flow_m.shape == (H, W, 3)
    other = predict(model, _tensor(other1), _tensor(other2), _K(), size=SIZE)
    batched = predict(model, torch.stack([_tensor(other1), _tensor(img1)]), torch.stack([_tensor(other2), _tensor(img2)]),
                      _K(), size=SIZE)
    assert batched.disparity_px.shape == (2, H, W) and batched.optical_flow_px.shape == (2, H, W, 2)
    for i, one in enumerate((other, single)):  # each batch element is its own pair, in order
        for field in ("disparity_px", "depth_m", "optical_flow_px", "scene_flow_m"):
            np.testing.assert_allclose(getattr(batched, field)[i], getattr(one, field), rtol=1e-4, atol=1e-4, err_msg=field)
    assert not np.allclose(other.disparity_px, single.disparity_px, rtol=1e-3, atol=1e-3)


#: The flip test: a principal point off the centre (KITTI's is at 0.49 W; 0.3 W makes the
#: flipped K differ by 40 % of the width), and a scene-flow step of 10 m per unit so that the
#: untrained network's motion (about 1.8 m) makes the intrinsics matter.
FLIP_CX_FRACTION = 0.3
FLIP_SF_UPDATE_SCALE = 10.0
#: predict runs the frozen inference snapshot, the hand-written blend the plain model: measured
#: difference 2.1e-7 (disparity, a width fraction) and 4.8e-6 m (scene flow, |sf| about 1.8 m).
#: The bugs it must catch: the flipped pass not flipped back (0.026 disparity, 2.9 m scene flow),
#: the flipped pass run with the unflipped K (2.3e-4, 0.046 m), the other flip convention's
#: principal point, one pixel off (9.2e-6, 1.9e-3 m).
FLIP_TOL = {"disparity": 4e-6, "scene_flow_m": 1e-4}
#: The flipped image's principal point per flip_convention (raft_msf.geometry.flip_intrinsics):
#: the mirror of c_x about the pixel centres, W - 1 - c_x, or the release's W - c_x.
FLIP_MIRROR = {"pixel": lambda w: w - 1, "release": lambda w: w}


def _flip_postprocessed_by_hand(model, img1, img2, K, size, convention="pixel"):
    """predict(..., flip_postprocess=True) written out: resize, plain + flipped pass, flip back, blend, resize back.

    Returns (disparity (H, W) width fraction, scene flow (H, W, 3) m) at the input size. The
    conventions, from REFERENCE.md §7.4 and raft_msf.geometry: pixel centres at integers, so a
    mirrored column u becomes W - 1 - u and c_x becomes W - 1 - c_x (``convention="release"``:
    W - c_x); the scene flow's x component changes sign; m_l = 1 - clamp(20 (x - 0.05), 0, 1) on
    x = linspace(0, 1, W), m_r its mirror.
    """
    h0, w0 = img1.shape[:2]
    h, w = size

    def resize(x, to):
        return torch.nn.functional.interpolate(x, size=to, mode="bilinear", align_corners=True)

    x1, x2 = resize(_tensor(img1)[None], size), resize(_tensor(img2)[None], size)
    sx, sy = w / w0, h / h0
    k_net = torch.tensor([[[K[0, 0] * sx, 0.0, K[0, 2] * sx], [0.0, K[1, 1] * sy, K[1, 2] * sy], [0.0, 0.0, 1.0]]],
                         dtype=torch.float32)
    k_flip = k_net.clone()
    k_flip[0, 0, 2] = FLIP_MIRROR[convention](w) - k_net[0, 0, 2]
    with torch.no_grad():
        plain = model(x1, x2, k_net)
        mirrored = model(torch.flip(x1, dims=[3]), torch.flip(x2, dims=[3]), k_flip)
    disp_l, sf_l = plain.disp[-1], plain.sf[-1]
    disp_r = torch.flip(mirrored.disp[-1], dims=[3])
    sf_r = torch.flip(mirrored.sf[-1], dims=[3]) * torch.tensor([-1.0, 1.0, 1.0]).view(1, 3, 1, 1)
    ramp = torch.linspace(0.0, 1.0, w)
    m_l = 1.0 - torch.clamp(20.0 * (ramp - 0.05), 0.0, 1.0)
    m_r = torch.flip(m_l, dims=[0])

    def blend(left, right):
        return m_r * left + m_l * right + (1.0 - m_l - m_r) * 0.5 * (left + right)

    disp = resize(blend(disp_l, disp_r), (h0, w0))[0, 0]
    sf = resize(blend(sf_l, sf_r), (h0, w0))[0].permute(1, 2, 0)
    return disp.numpy(), sf.numpy()


@pytest.mark.parametrize("convention", sorted(FLIP_MIRROR))
def test_flip_postprocess_is_the_blend_of_a_plain_and_a_flipped_pass(convention):
    model = tiny_model(sf_update_scale=FLIP_SF_UPDATE_SCALE).eval()
    img1, img2 = _images()
    K = _K()
    K[0, 2] = FLIP_CX_FRACTION * (W - 1)
    pred = predict(model, img1, img2, K, size=SIZE, flip_postprocess=True, flip_convention=convention)
    disp, sf = _flip_postprocessed_by_hand(model, img1, img2, K, SIZE, convention)
    np.testing.assert_allclose(pred.disparity, disp, rtol=0, atol=FLIP_TOL["disparity"])
    np.testing.assert_allclose(pred.scene_flow_m, sf, rtol=0, atol=FLIP_TOL["scene_flow_m"])
    # the blend is not one of the two passes: the flipped pass changed the result
    single = predict(model, img1, img2, K, size=SIZE)
    assert np.abs(pred.disparity - single.disparity).max() > 100 * FLIP_TOL["disparity"]
    assert np.abs(pred.scene_flow_m - single.scene_flow_m).max() > 100 * FLIP_TOL["scene_flow_m"]
    # depth and optical flow follow from the blended disparity and scene flow with the ORIGINAL K
    np.testing.assert_allclose(pred.disparity_px, pred.disparity * W, rtol=1e-6)
    Kt = torch.from_numpy(K).float()[None]
    flow = geometry.scene_flow_to_optical_flow(torch.from_numpy(pred.disparity)[None, None],
                                               torch.from_numpy(pred.scene_flow_m).permute(2, 0, 1)[None], Kt)
    np.testing.assert_allclose(pred.optical_flow_px, flow[0].permute(1, 2, 0).numpy(), rtol=1e-3, atol=1e-3)


def test_flip_postprocess_of_a_batch_blends_each_pair_with_its_own_mirror():
    model = tiny_model(sf_update_scale=FLIP_SF_UPDATE_SCALE).eval()
    pairs = [_images(seed=0), _images(seed=1)]
    K = _K()
    K[0, 2] = FLIP_CX_FRACTION * (W - 1)
    pred = predict(model, torch.stack([_tensor(a) for a, _ in pairs]), torch.stack([_tensor(b) for _, b in pairs]),
                   K, size=SIZE, flip_postprocess=True)
    for i, (img1, img2) in enumerate(pairs):
        disp, sf = _flip_postprocessed_by_hand(model, img1, img2, K, SIZE)
        np.testing.assert_allclose(pred.disparity[i], disp, rtol=0, atol=FLIP_TOL["disparity"], err_msg=f"pair {i}")
        np.testing.assert_allclose(pred.scene_flow_m[i], sf, rtol=0, atol=FLIP_TOL["scene_flow_m"], err_msg=f"pair {i}")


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
