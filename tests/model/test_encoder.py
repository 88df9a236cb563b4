import pytest
import torch
from torch import nn

from raft_msf.model import BasicEncoder, ResidualBlock
from raft_msf.model.encoder import InstanceNorm2d, fold_batch_norms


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


def test_residual_block_leaves_the_maps_its_hooks_saw_as_they_were():
    """The block's ReLU module runs three times; a forward hook on it (feature inspection) keeps its
    outputs, which must not be changed afterwards by the block, with or without autograd."""
    torch.manual_seed(0)
    block = ResidualBlock(8, 8, "instance", 1)
    seen = []
    block.relu.register_forward_hook(lambda module, args, out: seen.append((out, out.clone())))
    with torch.no_grad():
        block(torch.randn(1, 8, 12, 20))
    assert len(seen) == 3
    assert all(torch.equal(kept, copy) for kept, copy in seen)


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


def _trained_batch_norms(enc: BasicEncoder, seed: int = 0) -> BasicEncoder:
    """Non-trivial running statistics and affine parameters in every batch norm."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, nn.BatchNorm2d):
                for t, lo, hi in ((m.running_mean, -0.5, 0.5), (m.running_var, 0.3, 3.0), (m.weight, 0.5, 1.5),
                                  (m.bias, -0.3, 0.3)):
                    t.copy_(torch.empty(t.shape).uniform_(lo, hi, generator=g))
    return enc


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_fold_batch_norms_matches_the_eval_encoder(layout):
    torch.manual_seed(0)
    enc = _trained_batch_norms(BasicEncoder(16, "batch", dims=(8, 12, 16))).eval()
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    folded = fold_batch_norms(enc)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, nn.BatchNorm2d) for m in enc.modules()) == 15  # the original is untouched
    for k, v in enc.state_dict().items():
        assert torch.equal(v, before[k]), k
    x = torch.rand(2, 3, 32, 64).contiguous(memory_format=layout)
    with torch.no_grad():
        want = enc(x)
        got = folded(x)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))


def test_fold_batch_norms_in_float64_is_exact_to_rounding():
    enc = _trained_batch_norms(BasicEncoder(16, "batch", dims=(8, 12, 16))).double().eval()
    x = torch.rand(1, 3, 32, 64, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(fold_batch_norms(enc)(x), enc(x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("norm", ["instance", "group", "none"])
def test_fold_batch_norms_keeps_other_norms(norm):
    enc = BasicEncoder(16, norm, dims=(8, 12, 16)).eval()
    assert fold_batch_norms(enc) is enc


def test_fold_batch_norms_refuses_training_mode():
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norms(BasicEncoder(16, "batch", dims=(8, 12, 16)))
