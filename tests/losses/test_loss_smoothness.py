import math

import pytest
import torch

from raft_msf.losses import edge_aware_smoothness, edge_aware_smoothness_map

H, W = 8, 12


def _ramp(slope_x=0.3, slope_y=-0.2, channels=1):
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return (slope_x * u + slope_y * v + 1.0).expand(1, channels, H, W).clone()


def test_linear_ramp_is_smooth_inside_and_slope_at_the_border():
    image = torch.full((1, 3, H, W), 0.5, dtype=torch.float64)  # flat image: weights 1
    field = _ramp(0.3, 0.0)
    s = edge_aware_smoothness_map(field, image)
    assert torch.allclose(s[..., 1:-1], torch.zeros_like(s[..., 1:-1]))
    # Replicate padding: the second difference of the first and last column equals the slope.
    assert torch.allclose(s[..., [0, -1]], torch.full_like(s[..., [0, -1]], 0.3))
    assert math.isclose(edge_aware_smoothness(field, image).item(), 2 * 0.3 / W, rel_tol=1e-12)


def test_two_dimensional_ramp_interior_zero():
    image = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    s = edge_aware_smoothness_map(_ramp(0.3, -0.2, channels=3), image)
    assert s.shape == (1, 3, H, W)
    assert torch.allclose(s[..., 1:-1, 1:-1], torch.zeros_like(s[..., 1:-1, 1:-1]))


def test_quadratic_gives_its_second_derivative():
    image = torch.zeros(1, 3, H, W, dtype=torch.float64)
    u = torch.arange(W, dtype=torch.float64)
    field = (0.5 * u**2).expand(1, 1, H, W)
    s = edge_aware_smoothness_map(field, image)
    assert torch.allclose(s[..., 1:-1], torch.ones_like(s[..., 1:-1]))


def test_image_edge_downweights_the_penalty():
    beta = 10.0
    image = torch.zeros(1, 3, H, W, dtype=torch.float64)
    image[..., 6:] = 0.4  # vertical edge between columns 5 and 6
    field = torch.zeros(1, 1, H, W, dtype=torch.float64)
    field[..., 5] = 1.0  # spike: |d2x| = 2 at column 5, 1 at columns 4 and 6
    s = edge_aware_smoothness_map(field, image, beta=beta)
    # The forward difference at column 5 crosses the edge: weight exp(-beta * 0.4).
    assert torch.allclose(s[..., 5], torch.full_like(s[..., 5], 2 * math.exp(-beta * 0.4)))
    assert torch.allclose(s[..., 4], torch.ones_like(s[..., 4]))
    assert torch.allclose(edge_aware_smoothness_map(field, image, beta=0.0)[..., 5], torch.full_like(s[..., 5], 2.0))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="same batch size and spatial size"):
        edge_aware_smoothness(torch.rand(1, 1, H, W), torch.rand(1, 3, H, W + 1))
    with pytest.raises(ValueError, match="4-D"):
        edge_aware_smoothness(torch.rand(1, H, W), torch.rand(1, 3, H, W))
    with pytest.raises(ValueError, match="beta"):
        edge_aware_smoothness(torch.rand(1, 1, H, W), torch.rand(1, 3, H, W), beta=-1.0)


def test_edge_weight_averages_the_absolute_channel_gradients():
    """exp(-beta mean_c |dI/dx|): red rising where blue falls is an edge (|mean_c dI/dx| would be 0)."""
    x = torch.arange(6.0) * 0.1
    image = torch.stack([x, torch.zeros(6), 0.5 - x]).view(1, 3, 1, 6).expand(1, 3, 4, 6).contiguous()
    field = (torch.arange(6.0) ** 2).view(1, 1, 1, 6).expand(1, 1, 4, 6).contiguous()  # second difference 2
    got = edge_aware_smoothness_map(field, image, 10.0)
    torch.testing.assert_close(got[0, 0, :, 1:5], torch.full((4, 4), 2.0 * math.exp(-10.0 * 0.2 / 3)))
