"""SceneFlowAugmentation / resize_only: geometric consistency, shared photometric params, determinism."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from raft_msf import geometry
from raft_msf.data.augmentation import ResizeOnly, SceneFlowAugmentation, resample_crop, resize_only

KEYS = ("l1", "l2", "r1", "r2")


def _K(b: int, f: float, cx: float, cy: float) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K.expand(b, 3, 3).clone()


def _blob_images(points_px: torch.Tensor, h: int, w: int, sigma: float = 3.0) -> torch.Tensor:
    """(B, 3, H, W) float64 images with one Gaussian dot per sample at points_px (B, 2) (u, v)."""
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    du = u.unsqueeze(0) - points_px[:, 0].view(-1, 1, 1)
    dv = v.unsqueeze(0) - points_px[:, 1].view(-1, 1, 1)
    g = torch.exp(-(du**2 + dv**2) / (2 * sigma**2))
    return g.unsqueeze(1).expand(-1, 3, h, w).clone()


def _centroid(img: torch.Tensor) -> torch.Tensor:
    """(B, 2) intensity centroid (u, v) of channel 0 of (B, 3, H, W)."""
    x = img[:, 0]
    b, h, w = x.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=x.dtype), torch.arange(w, dtype=x.dtype), indexing="ij")
    mass = x.sum(dim=(1, 2))
    return torch.stack([(x * u).sum(dim=(1, 2)) / mass, (x * v).sum(dim=(1, 2)) / mass], dim=1)


@pytest.mark.parametrize("exact_corners", [False, True])
def test_geometric_consistency_dot_tracking(exact_corners):
    """A 3-D point projected with the new K lands where the resampled image shows its dot."""
    b, h, w = 6, 60, 100
    gen = torch.Generator().manual_seed(0)
    K_l = _K(b, 80.0, 49.0, 29.0)
    K_r = _K(b, 80.0, 51.5, 30.5)
    # One 3-D point per sample (and one per image), well inside all crops.
    pts = torch.stack(
        [torch.empty(b).uniform_(-1.0, 1.0, generator=gen), torch.empty(b).uniform_(-0.6, 0.6, generator=gen),
         torch.empty(b).uniform_(8.0, 12.0, generator=gen)], dim=1
    ).double()
    pts2 = pts + torch.tensor([0.5, -0.3, 0.4], dtype=torch.float64)

    def proj(K, P):
        return geometry.project(P.view(b, 3, 1, 1), K).view(b, 2)

    batch = {
        "l1": _blob_images(proj(K_l, pts), h, w).float(),
        "l2": _blob_images(proj(K_l, pts2), h, w).float(),
        "r1": _blob_images(proj(K_r, pts), h, w).float(),
        "r2": _blob_images(proj(K_r, pts2), h, w).float(),
        "K_l": K_l.float(),
        "K_r": K_r.float(),
        "name": ["x"] * b,
    }
    aug = SceneFlowAugmentation(
        output_size=(48, 72), scale_range=(0.7, 0.95), max_translation=0.2, photometric_prob=0.0,
        exact_corners=exact_corners,
    )
    out = aug(batch, generator=torch.Generator().manual_seed(1))
    assert out["name"] == batch["name"]  # other keys pass through
    assert out["aug_size"].tolist() == [[48, 72]] * b
    offsets = out["aug_offset"]
    assert float(offsets[:, 0].std()) > 0.5  # the crop really moves between samples
    assert not torch.allclose(offsets, offsets.round())  # sub-pixel crop starts
    for key, K_key, P in (("l1", "K_l", pts), ("l2", "K_l", pts2), ("r1", "K_r", pts), ("r2", "K_r", pts2)):
        assert out[key].shape == (b, 3, 48, 72)
        expected = proj(out[K_key].double(), P)
        found = _centroid(out[key].double())
        torch.testing.assert_close(found, expected, atol=0.03, rtol=0)


def test_wrong_intrinsics_would_fail_dot_tracking():
    """Guard on the test's power: K scaled by the other convention (exact_corners) misses by > 0.1 px."""
    b, h, w = 4, 60, 100
    K = _K(b, 80.0, 49.0, 29.0)
    P = torch.tensor([[0.9, 0.5, 9.0]] * b, dtype=torch.float64)
    img = _blob_images(geometry.project(P.view(b, 3, 1, 1), K).view(b, 2), h, w, sigma=4.0).float()
    batch = {k: img for k in KEYS} | {"K_l": K.float(), "K_r": K.float()}
    aug = SceneFlowAugmentation(output_size=(24, 36), scale_range=(0.7, 0.8), max_translation=0.2, photometric_prob=0.0)
    out = aug(batch, generator=torch.Generator().manual_seed(4))
    crop_w = torch.round(36.0 / out["aug_resize"][:, 0])
    crop_h = torch.round(24.0 / out["aug_resize"][:, 1])
    wrong = geometry.scale_intrinsics(
        geometry.crop_intrinsics(K, out["aug_offset"][:, 0], out["aug_offset"][:, 1]),
        (35.0 / (crop_w - 1)).view(b, 1), (23.0 / (crop_h - 1)).view(b, 1),
    )
    found = _centroid(out["l1"].double())
    right = geometry.project(P.view(b, 3, 1, 1), out["K_l"].double()).view(b, 2)
    off = geometry.project(P.view(b, 3, 1, 1), wrong).view(b, 2)
    assert (found - right).abs().max() < 0.03
    assert (found - off).abs().max() > 0.1


def test_resample_crop_identity_and_integer_shift():
    x = torch.rand(2, 3, 9, 13)
    same = resample_crop(x, torch.zeros(2, 2), torch.ones(2, 2), (9, 13))
    torch.testing.assert_close(same, x)
    shifted = resample_crop(x, torch.tensor([[2.0, 1.0], [0.0, 3.0]]), torch.ones(2, 2), (5, 8))
    torch.testing.assert_close(shifted[0], x[0, :, 1:6, 2:10])
    torch.testing.assert_close(shifted[1], x[1, :, 3:8, 0:8])


def _random_batch(b=3, h=20, w=36, seed=0):
    g = torch.Generator().manual_seed(seed)
    batch = {k: torch.rand(b, 3, h, w, generator=g) for k in KEYS}
    batch["K_l"] = _K(b, 30.0, 17.5, 9.5).float()
    batch["K_r"] = _K(b, 30.0, 16.0, 9.5).float()
    return batch


def test_photometric_params_shared_by_the_four_images_of_a_sample():
    b = 4
    base = torch.rand(b, 3, 12, 20, generator=torch.Generator().manual_seed(3))
    batch = {k: base.clone() for k in KEYS}
    batch["K_l"] = _K(b, 30.0, 9.5, 5.5).float()
    batch["K_r"] = _K(b, 30.0, 9.5, 5.5).float()
    # identity geometry: s = 1, no translation, output = input size
    aug = SceneFlowAugmentation(output_size=(12, 20), scale_range=(1.0, 1.0), max_translation=0.0, photometric_prob=1.0)
    g = torch.Generator().manual_seed(11)
    params = aug.sample_params(b, 12, 20, torch.Generator().manual_seed(11))
    out = aug(batch, generator=g)
    assert bool(out["aug_photometric"].all())
    torch.testing.assert_close(out["K_l"], batch["K_l"])
    for k in KEYS[1:]:
        torch.testing.assert_close(out[k], out["l1"])  # same params for the 4 images
    expected = (base ** params.gamma.view(b, 1, 1, 1).float()
                * (params.brightness.view(b, 1) * params.color).view(b, 3, 1, 1).float()).clamp(0, 1)
    torch.testing.assert_close(out["l1"], expected, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out["l1"][0], out["l1"][1])  # per-sample parameters differ
    assert float(out["l1"].max()) <= 1.0 and float(out["l1"].min()) >= 0.0
    lo, hi = aug.gamma_range
    assert bool(((params.gamma >= lo) & (params.gamma <= hi)).all())


def test_photometric_coin_per_batch_or_per_sample():
    batch = _random_batch(b=8)
    per_batch = SceneFlowAugmentation(output_size=(16, 24), photometric_prob=0.5)
    per_sample = SceneFlowAugmentation(output_size=(16, 24), photometric_prob=0.5, photometric_per_sample=True)
    seen_batch, mixed = set(), False
    for seed in range(12):
        a = per_batch(batch, generator=torch.Generator().manual_seed(seed))["aug_photometric"]
        assert bool(a.all()) or not bool(a.any())
        seen_batch.add(bool(a[0]))
        s = per_sample(batch, generator=torch.Generator().manual_seed(seed))["aug_photometric"]
        mixed = mixed or (bool(s.any()) and not bool(s.all()))
    assert seen_batch == {True, False} and mixed
    off = SceneFlowAugmentation(output_size=(20, 36), scale_range=(1.0, 1.0), max_translation=0.0, photometric_prob=0.0)
    out = off(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["r2"], batch["r2"])  # no photometric change at all


def test_determinism_with_seeded_generator():
    batch = _random_batch()
    aug = SceneFlowAugmentation(output_size=(16, 24))
    a = aug(batch, generator=torch.Generator().manual_seed(5))
    b = aug(batch, generator=torch.Generator().manual_seed(5))
    c = aug(batch, generator=torch.Generator().manual_seed(6))
    for k in KEYS + ("K_l", "K_r", "aug_offset"):
        assert torch.equal(a[k], b[k])
    assert not torch.equal(a["aug_offset"], c["aug_offset"])
    # translation bound and crop inside the image
    s = aug.sample_params(64, 370, 1224, torch.Generator().manual_seed(0))
    assert bool(((s.scale >= 0.93) & (s.scale <= 1.0)).all())
    assert bool((s.offset >= 0).all())
    assert bool((s.offset[:, 0] + s.crop_size[:, 1] <= 1224).all())
    assert bool((s.offset[:, 1] + s.crop_size[:, 0] <= 370).all())
    torch.testing.assert_close(s.resize[:, 0], 24 / torch.floor(1224 * s.scale))  # field factor W_out / floor(W s)
    centred = (torch.tensor([1224.0]) - s.crop_size[:, 1]) / 2
    assert bool(((s.offset[:, 0] - centred).abs() <= torch.clamp(1 - s.scale, max=0.07) * 0.5 * 1224 + 1e-9).all())


def test_bad_batches_raise():
    aug = SceneFlowAugmentation(output_size=(8, 8))
    batch = _random_batch()
    with pytest.raises(KeyError, match="r2"):
        aug({k: v for k, v in batch.items() if k != "r2"})
    bad = dict(batch)
    bad["l2"] = batch["l2"][:, :, :-1]
    with pytest.raises(ValueError, match="l2"):
        aug(bad)
    bad = dict(batch)
    bad["K_r"] = batch["K_r"][:1]
    with pytest.raises(ValueError, match="K_r"):
        aug(bad)
    with pytest.raises(ValueError, match="scale_range"):
        SceneFlowAugmentation(scale_range=(0.9, 1.1))


def test_resize_only_field_and_exact_conventions():
    x = torch.rand(2, 3, 10, 31)
    K = _K(2, 40.0, 15.0, 4.5)
    (r,), K_field = resize_only([x], K, size=(5, 16))
    torch.testing.assert_close(r, F.interpolate(x, size=(5, 16), mode="bilinear", align_corners=True))
    torch.testing.assert_close(K_field, geometry.scale_intrinsics(K, 16 / 31, 5 / 10))
    _, K_exact = resize_only([x], K, size=(5, 16), exact_corners=True)
    torch.testing.assert_close(K_exact[:, 0, 2], K[:, 0, 2] * 15 / 30)
    # exact variant matches the pixel map of align_corners=True: a column ramp u -> u * 15/30
    ramp = torch.arange(31, dtype=torch.float64).view(1, 1, 1, 31).expand(1, 3, 10, 31)
    (rr,), _ = resize_only([ramp], K[:1], size=(5, 16), exact_corners=True)
    torch.testing.assert_close(rr[0, 0, 0], torch.arange(16, dtype=torch.float64) * 30 / 15)
    batch = _random_batch(b=2)
    out = ResizeOnly((8, 12))(batch)
    assert out["l1"].shape == (2, 3, 8, 12) and out["aug_size"].tolist() == [[8, 12]] * 2
    torch.testing.assert_close(out["K_r"], geometry.scale_intrinsics(batch["K_r"], 12 / 36, 8 / 20))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_batch_matches_cpu():
    batch = _random_batch(b=2)
    aug = SceneFlowAugmentation(output_size=(16, 24), photometric_prob=1.0)
    cpu = aug(batch, generator=torch.Generator().manual_seed(2))
    gpu = aug({k: v.cuda() for k, v in batch.items()}, generator=torch.Generator().manual_seed(2))
    for k in KEYS + ("K_l", "K_r"):
        assert gpu[k].is_cuda
        torch.testing.assert_close(gpu[k].cpu(), cpu[k], atol=1e-5, rtol=1e-5)


# ---- geometry="release": the RAFT-MSF release's sampling grid -----------------------------------


def _release_crop_resize(images, K, scale, t_x, t_y, out_hw):
    """Augmentation_ScaleCrop of the release's augmentations.py, restated: (images, K) per sample.

    The output grid, centred at ((W_out - 1)/2, (H_out - 1)/2), is scaled by floor(W·s)/W_out,
    shifted by t (centred source coordinates), normalised by W/2 and sampled with
    grid_sample(align_corners=True) and zero padding; the intrinsics are cropped at
    the grid's first point + W/2 and divided by the scale.
    """
    b, _, h, w = images.shape
    h_out, w_out = out_hw
    imgs, Ks = [], []
    for i in range(b):
        sx = float(torch.floor(torch.tensor(w * float(scale[i]), dtype=torch.float64))) / w_out
        sy = float(torch.floor(torch.tensor(h * float(scale[i]), dtype=torch.float64))) / h_out
        xc = sx * (torch.arange(w_out, dtype=torch.float64) - (w_out - 1) / 2) + float(t_x[i])
        yc = sy * (torch.arange(h_out, dtype=torch.float64) - (h_out - 1) / 2) + float(t_y[i])
        gy, gx = torch.meshgrid(yc / h * 2, xc / w * 2, indexing="ij")
        grid = torch.stack([gx, gy], dim=-1).unsqueeze(0).to(images.dtype)
        imgs.append(F.grid_sample(images[i : i + 1], grid, mode="bilinear", padding_mode="zeros", align_corners=True))
        start_x = sx * (-(w_out - 1) / 2) + float(t_x[i]) + w / 2
        start_y = sy * (-(h_out - 1) / 2) + float(t_y[i]) + h / 2
        k = K[i].clone()
        k[0, 2] = (k[0, 2] - start_x) / sx
        k[1, 2] = (k[1, 2] - start_y) / sy
        k[0, 0] = k[0, 0] / sx
        k[1, 1] = k[1, 1] / sy
        Ks.append(k)
    return torch.cat(imgs), torch.stack(Ks)


def _consistent_crop_resize(images, K, x0, y0, w_crop, h_crop, out_hw):
    """The field's map, restated: output pixel u' samples x0 + u'·w_crop/W_out (border), K cropped at x0 and scaled."""
    b, _, h, w = images.shape
    h_out, w_out = out_hw
    imgs, Ks = [], []
    for i in range(b):
        xs = float(x0[i]) + torch.arange(w_out, dtype=torch.float64) * float(w_crop[i]) / w_out
        ys = float(y0[i]) + torch.arange(h_out, dtype=torch.float64) * float(h_crop[i]) / h_out
        gy, gx = torch.meshgrid(ys / (h - 1) * 2 - 1, xs / (w - 1) * 2 - 1, indexing="ij")
        grid = torch.stack([gx, gy], dim=-1).unsqueeze(0).to(images.dtype)
        imgs.append(F.grid_sample(images[i : i + 1], grid, mode="bilinear", padding_mode="border", align_corners=True))
        k = K[i].clone()
        k[0, 2] -= float(x0[i])
        k[1, 2] -= float(y0[i])
        k[0] *= w_out / float(w_crop[i])
        k[1] *= h_out / float(h_crop[i])
        Ks.append(k)
    return torch.cat(imgs), torch.stack(Ks)


def _one_draw(geometry_name, b=3, h=30, w=52, out_hw=(16, 28), seed=11):
    g = torch.Generator().manual_seed(0)
    batch = {k: torch.rand(b, 3, h, w, generator=g, dtype=torch.float64) for k in KEYS}
    batch["K_l"] = _K(b, 40.0, 25.5, 14.5)
    batch["K_r"] = _K(b, 40.0, 24.0, 14.5)
    kwargs = dict(output_size=out_hw, scale_range=(0.8, 0.95), max_translation=0.2, photometric_prob=0.0)
    aug = SceneFlowAugmentation(geometry=geometry_name, **kwargs)
    out = aug(batch, generator=torch.Generator().manual_seed(seed))
    # the draw itself (s, t) is the same for both geometries: read it from the consistent parameters
    p = SceneFlowAugmentation(**kwargs).sample_params(b, h, w, torch.Generator().manual_seed(seed))
    t_x = p.offset[:, 0] - (w - p.crop_size[:, 1]) / 2
    t_y = p.offset[:, 1] - (h - p.crop_size[:, 0]) / 2
    return batch, out, p, t_x, t_y


def test_release_geometry_matches_the_release_grid():
    batch, out, p, t_x, t_y = _one_draw("release")
    for img_key, K_key in (("l1", "K_l"), ("l2", "K_l"), ("r1", "K_r"), ("r2", "K_r")):
        ref_img, ref_K = _release_crop_resize(batch[img_key], batch[K_key], p.scale, t_x, t_y, (16, 28))
        torch.testing.assert_close(out[img_key], ref_img, atol=1e-12, rtol=0)
        torch.testing.assert_close(out[K_key], ref_K, atol=1e-12, rtol=0)
    # its images lag the intrinsics' claim by u/W source px: 0 at the left edge, ~1 px at the right
    u = torch.arange(28, dtype=torch.float64)
    claim = out["aug_offset"][:, :1] + u / out["aug_resize"][:, :1]
    params = SceneFlowAugmentation(output_size=(16, 28), scale_range=(0.8, 0.95), max_translation=0.2,
                                   geometry="release").sample_params(3, 30, 52, torch.Generator().manual_seed(11))
    shown = params.image_offset[:, :1] + u / params.image_resize[:, :1]
    lag = claim - shown
    torch.testing.assert_close(lag, claim / 52)
    assert 0 < float(lag.min()) < 0.2 and 0.8 < float(lag.max()) < 1.0


def test_default_geometry_is_the_consistent_map():
    batch, out, p, _, _ = _one_draw("consistent")
    default = SceneFlowAugmentation(output_size=(16, 28), scale_range=(0.8, 0.95), max_translation=0.2,
                                    photometric_prob=0.0)
    assert default.geometry == "consistent"
    again = default(batch, generator=torch.Generator().manual_seed(11))
    for img_key, K_key in (("l1", "K_l"), ("r2", "K_r")):
        ref_img, ref_K = _consistent_crop_resize(batch[img_key], batch[K_key], p.offset[:, 0], p.offset[:, 1],
                                                 p.crop_size[:, 1], p.crop_size[:, 0], (16, 28))
        torch.testing.assert_close(out[img_key], ref_img, atol=1e-12, rtol=0)
        torch.testing.assert_close(out[K_key], ref_K, atol=1e-12, rtol=0)
        assert torch.equal(again[img_key], out[img_key]) and torch.equal(again[K_key], out[K_key])
    release = _one_draw("release")[1]
    assert (release["K_l"][:, 0, 2] - out["K_l"][:, 0, 2]).abs().min() > 0.4  # the two really differ


def test_release_geometry_arguments():
    with pytest.raises(ValueError, match="geometry"):
        SceneFlowAugmentation(geometry="exact")
    with pytest.raises(ValueError, match="exact_corners"):
        SceneFlowAugmentation(geometry="release", exact_corners=True)
