import math

import pytest
import torch

from raft_msf import ops
from raft_msf.losses import disocclusion_mask, splat_visibility, stereo_occlusion_mask
from raft_msf.losses.occlusion import release_rule_splat_mass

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


def _loop_release_splat(flow):
    """Self-Mono-SF's forward-warp kernel rule, one source pixel at a time in flat (b, y, x) order."""
    b, _, h, w = flow.shape
    out = [0.0] * (b * h * w)
    for index in range(b * h * w - 1):  # the kernel never reaches the last index
        bb, rest = divmod(index, h * w)
        row, col = divmod(rest, w)
        x = col + flow[bb, 0, row, col].item()
        y = row + flow[bb, 1, row, col].item()
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        x0, y0 = math.floor(x), math.floor(y)
        if x0 < 0 or x0 + 1 >= w or y0 < 0 or y0 + 1 >= h:
            continue  # a tap outside: the whole splat is dropped
        corner = (bb * h + y0) * w + x0
        out[corner] += (x0 + 1 - x) * (y0 + 1 - y)
        out[corner + 1] += (x - x0) * (y0 + 1 - y)
        out[corner + w] += (x0 + 1 - x) * (y - y0)
        out[corner + w + 1] += (x - x0) * (y - y0)
    return torch.tensor(out, dtype=flow.dtype).view(b, 1, h, w)


def test_release_splat_rule_matches_a_pixel_loop():
    generator = torch.Generator().manual_seed(3)
    flow = torch.randn(2, 2, 5, 7, generator=generator, dtype=torch.float64) * 2.5  # many taps leave the map
    flow[0, :, 1, 2] = torch.tensor([1.0, 2.0])  # lands exactly on (3, 3): taps of weight 0 at x = 4, y = 4
    flow[1, :, 0, 0] = torch.tensor([6.0, 0.5])  # x = 6 = W - 1: its (weight 0) right taps are outside: dropped
    flow[1, 0, 2, 3] = float("nan")
    mass = release_rule_splat_mass(flow)
    torch.testing.assert_close(mass, _loop_release_splat(flow), rtol=0, atol=1e-14)
    assert not torch.allclose(mass, ops.forward_splat(torch.nan_to_num(flow, nan=1e9)))  # not the per-tap op


def test_release_splat_rule_never_splats_the_batchs_last_pixel():
    b = 2
    flow = torch.full((b, 2, H, W), 5.0 * W, dtype=torch.float64)  # everything leaves the map ...
    flow[-1, :, -1, -1] = torch.tensor([1.5 - (W - 1), 2.5 - (H - 1)])  # ... but the last pixel, to (1.5, 2.5)
    assert release_rule_splat_mass(flow).sum() == 0
    assert ops.forward_splat(flow).sum() == 1.0  # the per-tap op does splat it
    flow[-1, :, -1, -2] = torch.tensor([1.5 - (W - 2), 2.5 - (H - 1)])  # the one before it splats
    mass = release_rule_splat_mass(flow)
    assert mass.sum() == 1.0 and torch.equal(mass[-1, 0, 2:4, 1:3], torch.full((2, 2), 0.25, dtype=torch.float64))


def test_release_splat_rule_occludes_the_bottom_row_of_stereo_masks():
    generator = torch.Generator().manual_seed(1)
    disp = (1.0 + 3.0 * torch.rand(2, 1, H, W, generator=generator, dtype=torch.float64)) / W
    release = stereo_occlusion_mask(disp, splat_rule="release")
    per_tap = stereo_occlusion_mask(disp, splat_rule="per_tap")
    assert not release[..., -1, :].any()
    assert per_tap[..., -1, :].any()
    # Zero flow: every pixel keeps its own unit mass except the last row and column (a tap at x = W or y = H).
    visible = splat_visibility(torch.zeros(1, 2, H, W), splat_rule="release")
    assert visible[..., :-1, :-1].all() and not visible[..., -1, :].any() and not visible[..., :, -1].any()
    assert disocclusion_mask(torch.zeros(1, 2, H, W), splat_rule="release").sum() == (H - 1) * (W - 1)


def test_bad_splat_rule_raises_and_a_one_pixel_high_map_gets_no_mass():
    with pytest.raises(ValueError, match="splat_rule must be one of"):
        splat_visibility(torch.zeros(1, 2, H, W), splat_rule="kernel")
    assert torch.equal(release_rule_splat_mass(torch.zeros(1, 2, 1, W)), torch.zeros(1, 1, 1, W))
