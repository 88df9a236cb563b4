import pytest
import torch

from raft_msf.losses import photometric_distance, ssim_term
from raft_msf.losses.photometric import SSIM_C1


def _images(seed=0, shape=(2, 3, 12, 16), dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g, dtype=dtype), torch.rand(shape, generator=g, dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identical_images_give_zero(dtype):
    x, _ = _images(dtype=dtype)
    out = photometric_distance(x, x.clone())
    assert out.shape == (2, 1, 12, 16) and out.dtype == dtype
    assert torch.allclose(out, torch.zeros_like(out), atol=1e-6)


def test_ssim_term_bounds_and_zero_border():
    x, y = _images()
    term = ssim_term(x, y)
    assert term.shape == x.shape
    assert term.min() >= 0 and term.max() <= 1
    assert term[..., 1:-1, 1:-1].mean() > 0.1  # random images are dissimilar
    border = torch.ones_like(term, dtype=torch.bool)
    border[..., 1:-1, 1:-1] = False
    assert torch.all(term[border] == 0)


def test_ssim_term_of_constant_images_matches_closed_form():
    # Constant images: all variances vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1).
    a, b = 0.2, 0.7
    x = torch.full((1, 3, 6, 7), a, dtype=torch.float64)
    y = torch.full((1, 3, 6, 7), b, dtype=torch.float64)
    ssim = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    expected = (1 - ssim) / 2
    term = ssim_term(x, y)
    assert torch.allclose(term[..., 1:-1, 1:-1], torch.full_like(term[..., 1:-1, 1:-1], expected))


def test_photometric_weights_split_l1_sum_and_ssim_mean():
    x, y = _images()
    l1_sum = (x - y).abs().sum(dim=1, keepdim=True)
    ssim_mean = ssim_term(x, y).mean(dim=1, keepdim=True)
    assert torch.allclose(photometric_distance(x, y, ssim_weight=0.0), l1_sum)
    assert torch.allclose(photometric_distance(x, y, ssim_weight=1.0), ssim_mean)
    assert torch.allclose(photometric_distance(x, y), 0.15 * l1_sum + 0.85 * ssim_mean)


def test_gradient_reaches_both_images():
    x, y = _images(shape=(1, 2, 4, 5))
    x.requires_grad_(True)
    y.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: photometric_distance(a, b).sum(), (x, y), fast_mode=True)


@pytest.mark.parametrize(
    "x_shape, y_shape, match",
    [((1, 3, 8, 8), (1, 3, 8, 9), "same shape"), ((3, 8, 8), (3, 8, 8), "4-D"), ((1, 3, 2, 8), (1, 3, 2, 8), "H, W >= 3")],
)
def test_bad_inputs_raise(x_shape, y_shape, match):
    with pytest.raises(ValueError, match=match):
        photometric_distance(torch.rand(x_shape), torch.rand(y_shape))


def test_bad_ssim_weight_raises():
    x, y = _images()
    with pytest.raises(ValueError, match="ssim_weight"):
        photometric_distance(x, y, ssim_weight=1.5)


def _ssim_term_avg_pool(x, y):
    """The avg_pool2d formulation (Self-Mono-SF / MonoDepth _SSIM) that ssim_term must reproduce."""
    import torch.nn.functional as F

    from raft_msf.losses.photometric import SSIM_C2

    def pool(t):
        return F.avg_pool2d(t, 3, stride=1)

    mu_x, mu_y = pool(x), pool(y)
    sigma_x = pool(x * x) - mu_x * mu_x
    sigma_y = pool(y * y) - mu_y * mu_y
    sigma_xy = pool(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return F.pad(((1 - num / den) / 2).clamp(0, 1), (1, 1, 1, 1))


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("shape", [(2, 3, 12, 16), (1, 6, 3, 3), (1, 1, 5, 40)])
def test_ssim_term_matches_avg_pool_formulation_values_and_gradients(dtype, tol, shape):
    x, y = _images(seed=3, shape=shape, dtype=dtype)
    x.requires_grad_(True)
    y.requires_grad_(True)
    weights = torch.rand(shape, generator=torch.Generator().manual_seed(4), dtype=dtype)
    ours = ssim_term(x, y)
    expected = _ssim_term_avg_pool(x, y)
    assert torch.allclose(ours, expected, rtol=0, atol=tol)
    grads = torch.autograd.grad((ours * weights).sum(), (x, y))
    expected_grads = torch.autograd.grad((expected * weights).sum(), (x, y))
    for g, e in zip(grads, expected_grads):
        assert torch.allclose(g, e, rtol=1e-4 if dtype == torch.float32 else 1e-9, atol=tol * 10)


# ---- soft census (sf_photometric="census") --------------------------------------------------


def _textured(seed=0, h=16, w=20):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g, dtype=torch.float64) * 0.8 + 0.1


def test_census_zero_for_identical_and_offset_images():
    from raft_msf.losses.photometric import census_distance

    x = _textured()
    assert census_distance(x, x).abs().max() == 0
    # The descriptor compares each pixel with its neighbours: an additive brightness offset cancels.
    torch.testing.assert_close(census_distance(x, x + 0.05), torch.zeros(1, 1, 16, 20, dtype=torch.float64))


def test_census_range_border_and_shift_sensitivity():
    from raft_msf.losses.photometric import CENSUS_WINDOW, census_distance

    x = _textured()
    shifted = torch.roll(x, 1, dims=-1)
    d = census_distance(x, shifted)
    r = CENSUS_WINDOW // 2
    assert d.shape == (1, 1, 16, 20)
    assert d[..., :r, :].abs().max() == 0 and d[..., :, -r:].abs().max() == 0
    assert ((d >= 0) & (d < 1)).all()
    assert d[..., r:-r, r:-r].mean() > 0.3  # random texture shifted by a pixel: orderings disagree


def test_census_selected_by_photometric_distance_and_differentiable():
    from raft_msf.losses.photometric import census_distance

    x = _textured(1, 9, 9)
    y = _textured(2, 9, 9).requires_grad_(True)
    torch.testing.assert_close(photometric_distance(x, y, kind="census"), census_distance(x, y))
    assert torch.autograd.gradcheck(lambda t: census_distance(x, t).sum(), (y,))
    with pytest.raises(ValueError, match="photometric kind"):
        photometric_distance(x, y, kind="ncc")
    with pytest.raises(ValueError, match="H, W >= 7"):
        census_distance(x[..., :6, :], y[..., :6, :])
