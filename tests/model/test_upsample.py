import pytest
import torch

from raft_msf.model import convex_upsample


def naive_convex_upsample(x, mask, factor):
    """Loop reference: out[:, :, f*y+i, f*x+j] = sum_k softmax_k(mask[k, i, j]) * x_pad[y+ky, x+kx]."""
    b, c, h, w = x.shape
    m = mask.view(b, 9, factor, factor, h, w).softmax(dim=1)
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1))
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


@pytest.mark.parametrize("factor", [2, 8])
def test_matches_naive_loop(factor):
    torch.manual_seed(0)
    x = torch.randn(2, 3, 3, 4, dtype=torch.float64)
    mask = torch.randn(2, 9 * factor * factor, 3, 4, dtype=torch.float64)
    torch.testing.assert_close(convex_upsample(x, mask, factor), naive_convex_upsample(x, mask, factor))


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
