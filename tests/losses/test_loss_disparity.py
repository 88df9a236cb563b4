import pytest
import torch

from raft_msf.losses import disparity_loss, photometric_distance, reconstruct_left_from_right, stereo_occlusion_mask


def test_integer_shift_is_exact_and_uses_d_times_w(texture_fn):
    # Pins the decision: the shift is d * W pixels (not d * (W - 1)).
    h, w, shift = 6, 20, 3
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    img_right = texture_fn(u, v).unsqueeze(0)
    disp = torch.full((1, 1, h, w), shift / w, dtype=torch.float64)
    recon, inside = reconstruct_left_from_right(img_right, disp)
    assert torch.allclose(recon[..., shift:], img_right[..., :-shift], atol=1e-12)
    assert not inside[..., :shift].any() and inside[..., shift:].all()


def test_constructed_stereo_pair_gives_near_zero_loss(plane_scene):
    s = plane_scene
    occ = stereo_occlusion_mask(s.disp_r1)
    right = disparity_loss(s.img_l1, s.img_r1, s.disp_l1, occ)
    wrong = disparity_loss(s.img_l1, s.img_r1, s.disp_l1 * 1.3, occ)
    assert right.photometric < 1e-3
    assert wrong.photometric > 20 * right.photometric
    assert right.smoothness == 0  # constant disparity


def test_identical_views_at_zero_disparity_give_zero(plane_scene):
    s = plane_scene
    terms = disparity_loss(s.img_l1, s.img_l1, torch.zeros_like(s.disp_l1), None)
    assert terms.photometric.abs() < 1e-12


def test_gradient_reaches_the_disparity(plane_scene):
    s = plane_scene
    disp = (s.disp_l1 * 1.1).requires_grad_(True)
    terms = disparity_loss(s.img_l1, s.img_r1, disp, stereo_occlusion_mask(s.disp_r1))
    (terms.photometric + terms.smoothness).backward()
    assert disp.grad is not None and disp.grad.abs().sum() > 0 and torch.isfinite(disp.grad).all()


def test_bad_inputs_raise(plane_scene):
    s = plane_scene
    with pytest.raises(ValueError, match="1 channel"):
        disparity_loss(s.img_l1, s.img_r1, s.sf_fwd, None)
    with pytest.raises(ValueError, match="same shape"):
        disparity_loss(s.img_l1, s.img_r1[..., :-1], s.disp_l1, None)
    with pytest.raises(ValueError, match="bool"):
        disparity_loss(s.img_l1, s.img_r1, s.disp_l1, torch.ones_like(s.disp_l1))
    with pytest.raises(ValueError, match="3 channel"):
        disparity_loss(s.img_l1[:, :1], s.img_r1[:, :1], s.disp_l1, None)


def test_stereo_shift_width_minus_one_is_the_release_shift(texture_fn):
    # The release samples at linspace(0, 1, W) - d: a shift of d * (W - 1) pixels.
    h, w, shift = 6, 20, 3
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    img_right = texture_fn(u, v).unsqueeze(0)
    disp = torch.full((1, 1, h, w), shift / (w - 1), dtype=torch.float64)
    recon, inside = reconstruct_left_from_right(img_right, disp, stereo_shift="width_minus_one")
    assert torch.allclose(recon[..., shift:], img_right[..., :-shift], atol=1e-12)
    assert not inside[..., :shift].any() and inside[..., shift:].all()
    default, _ = reconstruct_left_from_right(img_right, disp)  # d * W = 3.16 px: not the integer shift
    assert not torch.allclose(default[..., shift:], img_right[..., :-shift], atol=1e-3)
    with pytest.raises(ValueError, match="stereo_shift must be one of"):
        reconstruct_left_from_right(img_right, disp, stereo_shift="w")


def test_out_of_image_zero_keeps_the_zero_padded_matches(plane_scene):
    # 2.5 px: the matches of columns 0..2 leave the right image (column 2 only by half a tap).
    s = plane_scene
    w = s.img_l1.shape[-1]
    disp = torch.full_like(s.disp_l1, 2.5 / w)
    occ = torch.ones_like(disp, dtype=torch.bool)
    recon, inside = reconstruct_left_from_right(s.img_r1, disp)
    rho = photometric_distance(s.img_l1, recon)
    exclude = disparity_loss(s.img_l1, s.img_r1, disp, occ).photometric
    zero = disparity_loss(s.img_l1, s.img_r1, disp, occ, out_of_image="zero").photometric
    torch.testing.assert_close(exclude, rho[inside].mean(), rtol=1e-12, atol=0)
    torch.testing.assert_close(zero, rho.mean(), rtol=1e-12, atol=0)  # every pixel, the zero-padded samples kept
    assert (~inside).sum() == 3 * s.img_l1.shape[-2] and zero > exclude
    occ[..., :, 5] = False  # the stereo mask still applies
    torch.testing.assert_close(disparity_loss(s.img_l1, s.img_r1, disp, occ, out_of_image="zero").photometric,
                               rho[occ].mean(), rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="out_of_image must be one of"):
        disparity_loss(s.img_l1, s.img_r1, disp, occ, out_of_image="drop")
