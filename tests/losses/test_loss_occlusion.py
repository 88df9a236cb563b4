import pytest
import torch

from raft_msf.losses import disocclusion_mask, splat_visibility, stereo_occlusion_mask

H, W = 8, 16


def _const_disp(pixels, batch=1):
    return torch.full((batch, 1, H, W), pixels / W, dtype=torch.float64)


def test_constant_integer_disparity_hides_exactly_the_left_columns():
    mask = stereo_occlusion_mask(_const_disp(3.0))
    assert mask.dtype == torch.bool and mask.shape == (1, 1, H, W)
    assert not mask[..., :3].any()
    assert mask[..., 3:].all()


def test_constant_fractional_disparity():
    # 2.5 px: left column x gets 0.5 from right pixels x-2 and x-3, so full mass from x = 3 on;
    # column 2 gets only 0.5, which is not > 0.5.
    mask = stereo_occlusion_mask(_const_disp(2.5))
    assert not mask[..., :3].any()
    assert mask[..., 3:].all()


def test_zero_flow_is_all_visible():
    assert disocclusion_mask(torch.zeros(2, 2, H, W)).all()


def test_fallback_to_all_ones_below_half_visible():
    raw = splat_visibility(torch.cat([torch.full((1, 1, H, W), 9.0), torch.zeros(1, 1, H, W)], dim=1))
    assert raw.float().mean() < 0.5  # 9 of 16 columns leave the image
    assert disocclusion_mask(torch.cat([torch.full((1, 1, H, W), 9.0), torch.zeros(1, 1, H, W)], dim=1)).all()
    assert stereo_occlusion_mask(_const_disp(9.0)).all()
    assert not stereo_occlusion_mask(_const_disp(7.0))[..., :7].any()  # 9/16 visible: no fallback


def test_fallback_counts_the_whole_batch():
    # Sample 0 fully visible, sample 1 only 7/16 visible: 23/32 of the batch is visible, no fallback.
    disp = torch.cat([_const_disp(0.0), _const_disp(9.0)], dim=0)
    mask = stereo_occlusion_mask(disp)
    assert mask[0].all()
    assert not mask[1, ..., :9].any() and mask[1, ..., 9:].all()


def test_huge_and_non_finite_flow_is_clamped_or_dropped():
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0] = 1e30
    flow[:, 1, 0, 0] = float("nan")
    assert disocclusion_mask(flow).all()  # nothing lands inside: fallback


def test_masks_are_detached():
    disp = _const_disp(2.0).requires_grad_(True)
    flow = torch.zeros(1, 2, H, W, requires_grad=True)
    assert not stereo_occlusion_mask(disp).requires_grad
    assert not disocclusion_mask(flow).requires_grad


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="2 channel"):
        disocclusion_mask(torch.zeros(1, 3, H, W))
    with pytest.raises(ValueError, match="1 channel"):
        stereo_occlusion_mask(torch.zeros(1, 2, H, W))
