import pytest
import torch

import torch.nn.functional as F

from raft_msf.losses.smoothness import edge_aware_smoothness
from raft_msf.model import RAFTMSF, convex_upsample
from raft_msf.model.upsample import BILINEAR_MIN_WEIGHT, bilinear_mask_logits
from raft_msf.ops import reference


def naive_convex_upsample(x, mask, factor, padding="zeros"):
    """Loop reference: out[:, :, f*y+i, f*x+j] = sum_k softmax_k(mask[k, i, j]) * x_pad[y+ky, x+kx]."""
    b, c, h, w = x.shape
    m = mask.view(b, 9, factor, factor, h, w).softmax(dim=1)
    xp = F.pad(x, (1, 1, 1, 1), mode="replicate" if padding == "replicate" else "constant")
    out = torch.zeros(b, c, h * factor, w * factor, dtype=x.dtype)
    for y in range(h):
        for xx in range(w):
            for i in range(factor):
                for j in range(factor):
                    acc = torch.zeros(b, c, dtype=x.dtype)
                    for k in range(9):
                        ky, kx = divmod(k, 3)
                        acc += m[:, k, i, j, y, xx].unsqueeze(1) * xp[:, :, y + ky, xx + kx]
                    out[:, :, factor * y + i, factor * xx + j] = acc
    return out


@pytest.mark.parametrize("padding", ["zeros", "replicate"])
@pytest.mark.parametrize("factor", [2, 8])
def test_matches_naive_loop(factor, padding):
    torch.manual_seed(0)
    x = torch.randn(2, 3, 3, 4, dtype=torch.float64)
    mask = torch.randn(2, 9 * factor * factor, 3, 4, dtype=torch.float64)
    torch.testing.assert_close(convex_upsample(x, mask, factor, padding),
                               naive_convex_upsample(x, mask, factor, padding))


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("padding", ["zeros", "replicate"])
def test_gradients_match_the_naive_loop(padding, batch):
    torch.manual_seed(1)
    x = torch.randn(batch, 4, 2, 3, dtype=torch.float64, requires_grad=True)
    mask = torch.randn(batch, 9 * 4, 2, 3, dtype=torch.float64, requires_grad=True)
    g = torch.randn(batch, 4, 4, 6, dtype=torch.float64)
    got = torch.autograd.grad(convex_upsample(x, mask, 2, padding), (x, mask), g)
    want = torch.autograd.grad(naive_convex_upsample(x, mask, 2, padding), (x, mask), g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    assert torch.autograd.gradcheck(lambda a, m: convex_upsample(a, m, 2, padding), (x, mask))


def test_gradient_to_one_input_only_and_second_derivatives():
    torch.manual_seed(2)
    x = torch.randn(2, 3, 2, 3, dtype=torch.float64)
    mask = torch.randn(2, 9 * 4, 2, 3, dtype=torch.float64)
    g = torch.randn(2, 3, 4, 6, dtype=torch.float64)
    # the op (the fused kernel, first order) and the pure-torch formulation that training runs
    for upsample in (convex_upsample, reference.convex_upsample):
        for wants in ((True, False), (False, True)):
            a, m = x.clone().requires_grad_(wants[0]), mask.clone().requires_grad_(wants[1])
            (got,) = torch.autograd.grad(upsample(a, m, 2), [t for t in (a, m) if t.requires_grad], g)
            a2, m2 = x.clone().requires_grad_(wants[0]), mask.clone().requires_grad_(wants[1])
            (want,) = torch.autograd.grad(naive_convex_upsample(a2, m2, 2), [t for t in (a2, m2) if t.requires_grad], g)
            torch.testing.assert_close(got, want)
    a, m = x.clone().requires_grad_(), mask.clone().requires_grad_()
    assert torch.autograd.gradgradcheck(lambda u, v: reference.convex_upsample(u, v, 2), (a, m))


def test_replicate_padding_keeps_a_constant_field_constant_to_the_border():
    # Pure ego-translation: every static point has the scene flow -T. Zero padding ramps it to
    # zero along the border (the release); replicate padding keeps it exactly, for any mask.
    torch.manual_seed(0)
    sf = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, 4, 6).contiguous()
    mask = torch.randn(1, 576, 4, 6)
    torch.testing.assert_close(convex_upsample(sf, mask, 8, "replicate"), sf.repeat_interleave(8, 2).repeat_interleave(8, 3))
    zero_padded = convex_upsample(sf, mask, 8, "zeros")
    assert zero_padded[0, 2, 0, 0] > -0.9  # the corner is pulled towards 0


def test_bilinear_mask_logits_give_bilinear_interpolation():
    # Sub-pixel (i, j) of cell (y, x) sits at (y + i/8, x + j/8) low-resolution pixels.
    torch.manual_seed(0)
    h, w, f = 5, 6, 8
    x = torch.randn(2, 3, h, w, dtype=torch.float64)
    mask = bilinear_mask_logits(f).double().view(1, -1, 1, 1).expand(2, -1, h, w)
    up = convex_upsample(x, mask, f, "replicate")
    gy, gx = torch.meshgrid(torch.arange(h * f) / f, torch.arange(w * f) / f, indexing="ij")
    grid = torch.stack([gx / (w - 1) * 2 - 1, gy / (h - 1) * 2 - 1], -1)[None].expand(2, -1, -1, -1).double()
    ref = F.grid_sample(x, grid, align_corners=True, padding_mode="border")
    # Within the floor: each unused neighbour keeps BILINEAR_MIN_WEIGHT before normalisation.
    tol = 9 * BILINEAR_MIN_WEIGHT * x.abs().max().item() * 2
    torch.testing.assert_close(up, ref, atol=tol, rtol=0)


def test_bilinear_start_keeps_an_affine_field_smooth():
    # The measured cause of the collapse (issue 9): a random mask makes a smooth field blocky, so
    # the 3-D smoothness grows with |sf|; the bilinear start does not.
    torch.manual_seed(0)
    h, w = 6, 10
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    field = (0.05 * xx - 0.03 * yy - 1.0).expand(1, 3, h, w)
    image = torch.zeros(1, 3, 8 * h, 8 * w, dtype=torch.float64)
    random_mask = torch.randn(1, 576, h, w, dtype=torch.float64)
    bilinear = bilinear_mask_logits(8).double().view(1, -1, 1, 1).expand(1, -1, h, w)
    rough = edge_aware_smoothness(convex_upsample(field, random_mask, 8, "replicate"), image)
    smooth = edge_aware_smoothness(convex_upsample(field, bilinear, 8, "replicate"), image)
    assert smooth < rough / 50


@pytest.mark.parametrize("mask_init", ["bilinear", "default"])
def test_model_mask_init(mask_init):
    model = RAFTMSF(feature_dim=16, hidden_dim=8, context_dim=8, encoder_dims=(8, 8, 16), motion_corr_dims=(8, 8),
                    motion_state_dims=(4, 4), motion_dim=16, head_dims=(4, 4), mask_dim=8, disp_init_dim=8,
                    corr_radius=1, corr_levels=2, mask_init=mask_init)
    last = model.update_block.mask[-1]
    if mask_init == "bilinear":
        assert torch.count_nonzero(last.weight) == 0
        torch.testing.assert_close(last.bias.detach(), bilinear_mask_logits(8))
    else:
        assert torch.count_nonzero(last.weight) > 0


def test_constant_preserved_away_from_border_and_no_rescale():
    x = torch.full((1, 1, 4, 5), 0.15)
    mask = torch.randn(1, 576, 4, 5)
    up = convex_upsample(x, mask, 8)
    assert up.shape == (1, 1, 32, 40)
    # Interior cells only use in-image neighbours: a convex combination of 0.15 is 0.15 (no x8).
    torch.testing.assert_close(up[..., 8:-8, 8:-8], torch.full_like(up[..., 8:-8, 8:-8], 0.15))


def test_mask_shape_error():
    with pytest.raises(ValueError, match="mask must have shape"):
        convex_upsample(torch.zeros(1, 1, 4, 4), torch.zeros(1, 64, 4, 4), 8)


def test_bad_padding_and_bilinear_arguments():
    with pytest.raises(ValueError, match="padding must be one of"):
        convex_upsample(torch.zeros(1, 1, 2, 2), torch.zeros(1, 36, 2, 2), 2, "reflect")
    with pytest.raises(ValueError, match="min_weight"):
        bilinear_mask_logits(8, 0.0)
    with pytest.raises(ValueError, match="factor"):
        bilinear_mask_logits(0)
