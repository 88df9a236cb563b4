import pytest
import torch
from torch import nn

from raft_msf.model import BasicEncoder, ResidualBlock
from raft_msf.model.encoder import InstanceNorm2d


@pytest.mark.parametrize("norm", ["instance", "batch", "group", "none"])
def test_output_is_one_eighth(norm):
    enc = BasicEncoder(40, norm, dims=(8, 12, 16))
    out = enc(torch.rand(2, 3, 64, 128))
    assert out.shape == (2, 40, 8, 16)
    assert torch.isfinite(out).all()


def test_release_parameter_counts():
    # REFERENCE.md §3.7: fnet (instance norm, no norm parameters) and cnet (batch norm).
    assert sum(p.numel() for p in BasicEncoder(256, "instance").parameters()) == 1_066_848
    assert sum(p.numel() for p in BasicEncoder(256, "batch").parameters()) == 1_069_728


def test_instance_norm_encoder_is_per_image():
    enc = BasicEncoder(16, "instance", dims=(8, 12, 16))
    a, b = torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64)
    both = enc(torch.cat([a, b]))
    torch.testing.assert_close(both[:1], enc(a), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both[1:], enc(b), rtol=1e-5, atol=1e-5)


def test_kaiming_fan_out_init():
    torch.manual_seed(0)
    enc = BasicEncoder(256, "instance")
    w = enc.layer1[0].conv1.weight  # 64 -> 64, 3x3: std = sqrt(2 / fan_out) = sqrt(2 / 576)
    assert abs(w.std().item() - (2.0 / 576) ** 0.5) < 0.005


def test_residual_block_downsample_only_when_needed():
    assert ResidualBlock(8, 8, "batch", 1).downsample is None
    assert isinstance(ResidualBlock(8, 16, "batch", 2).downsample, nn.Sequential)


def test_bad_arguments():
    with pytest.raises(ValueError, match="norm must be one of"):
        BasicEncoder(16, "layer")
    with pytest.raises(ValueError, match="three positive stage widths"):
        BasicEncoder(16, "batch", dims=(8, 16))


@pytest.mark.parametrize("batch", [1, 3])
def test_channels_last_instance_norm_matches_torch(batch):
    # InstanceNorm2d keeps a channels-last input channels-last (batch norm per image) and equals
    # torch's instance norm, values and gradients; contiguous inputs run torch's own code.
    g = torch.Generator().manual_seed(batch)
    x = (3.0 * torch.randn(batch, 6, 5, 7, generator=g) + 1.5).requires_grad_()
    xc = x.detach().contiguous(memory_format=torch.channels_last).requires_grad_()
    ours, ref = InstanceNorm2d(6), nn.InstanceNorm2d(6)
    want, got = ref(x), ours(xc)
    assert got.is_contiguous(memory_format=torch.channels_last) and not got.is_contiguous()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    w = torch.randn(want.shape, generator=g)
    (gw,), (gg,) = torch.autograd.grad(want, x, w), torch.autograd.grad(got, xc, w)
    torch.testing.assert_close(gg, gw, rtol=1e-4, atol=1e-5)
    assert torch.equal(ours(x.detach()), ref(x.detach()))


def test_encoder_keeps_the_channels_last_layout():
    torch.manual_seed(0)
    for norm in ("instance", "batch"):
        enc = BasicEncoder(16, norm, dims=(8, 12, 16)).eval()
        x = torch.rand(2, 3, 32, 64)
        with torch.no_grad():
            out = enc(x.contiguous(memory_format=torch.channels_last))
            want = enc(x)
        assert out.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-4)
