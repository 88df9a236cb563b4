import torch

from raft_msf.losses._utils import channel_norm


def test_channel_norm_matches_torch_norm_values_and_gradients():
    torch.manual_seed(0)
    x = torch.randn(2, 3, 5, 7, dtype=torch.float64)
    x[0, :, 1, 2] = 0  # a zero vector: torch.norm's gradient there is 0
    x[1, :, 4, 6] = torch.tensor([1e-200, 0.0, 0.0], dtype=torch.float64)  # squares underflow to 0
    a = x.clone().requires_grad_()
    b = x.clone().requires_grad_()
    got, want = channel_norm(a), b.norm(p=2, dim=1, keepdim=True)
    assert got.shape == (2, 1, 5, 7)
    g = torch.randn_like(want)
    (ga,) = torch.autograd.grad(got, a, g)
    (gb,) = torch.autograd.grad(want, b, g)
    torch.testing.assert_close(got[1, :, :4], want[1, :, :4])
    torch.testing.assert_close(got[0], want[0])
    assert torch.isfinite(ga).all()
    assert (ga[0, :, 1, 2] == 0).all() and (gb[0, :, 1, 2] == 0).all()
    torch.testing.assert_close(ga[0], gb[0])
    y = torch.randn(1, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(channel_norm, (y,))


def test_channel_norm_float32_one_channel_is_abs():
    x = torch.tensor([[[[-3.0, 0.0, 2.5]]]])
    assert torch.equal(channel_norm(x), x.abs())
