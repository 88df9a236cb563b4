"""FusedEncoder (raft_msf.model.fused_encoder): an encoder's inference formulation against the encoder itself."""

import copy
import io

import pytest
import torch
from torch import nn

from raft_msf.model.encoder import BasicEncoder, InstanceNorm2d, fold_batch_norms
from raft_msf.model.fused_encoder import FusedEncoder
from raft_msf.model.packed import packing_available

pytestmark = pytest.mark.skipif(not packing_available(), reason="this torch build has no oneDNN ops")

DIMS = (8, 12, 16)


def encoder(norm: str, seed: int = 0) -> BasicEncoder:
    torch.manual_seed(seed)
    enc = BasicEncoder(output_dim=20, norm=norm, dims=DIMS)
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, nn.BatchNorm2d):  # statistics that make folding matter
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return enc.eval()


def images(b: int = 2, h: int = 24, w: int = 40) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("norm", ["instance", "batch", "none"])
def test_fused_equals_the_encoder(norm, channels_last):
    enc = encoder(norm)
    folded = fold_batch_norms(enc)
    fused = FusedEncoder(folded)
    x = images()
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want, got = enc(x), fused(x)
    assert got.shape == want.shape == (2, 20, 3, 5) and got.is_contiguous(memory_format=torch.channels_last)
    if norm == "instance":  # the statistics are summed in another order
        torch.testing.assert_close(got, want, rtol=1e-4, atol=2e-5)
    else:  # the same convolutions, ReLU and adds: the folded encoder's bits
        with torch.no_grad():
            assert torch.equal(got, folded(x.contiguous(memory_format=torch.channels_last)))
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_supports():
    assert FusedEncoder.supports(encoder("instance"))
    assert FusedEncoder.supports(fold_batch_norms(encoder("batch")))
    assert not FusedEncoder.supports(encoder("batch"))  # unfolded batch norms
    assert not FusedEncoder.supports(encoder("group"))
    assert not FusedEncoder.supports(encoder("instance").train())
    assert not FusedEncoder.supports(encoder("instance").double())
    affine = encoder("instance")
    affine.norm1 = InstanceNorm2d(DIMS[0], affine=True).eval()
    assert not FusedEncoder.supports(affine)
    assert not FusedEncoder.supports(nn.Conv2d(3, 3, 1))
    with pytest.raises(ValueError, match="encoder must be an eval-mode float32 CPU BasicEncoder"):
        FusedEncoder(encoder("group"))


def test_it_copies_the_weights_and_holds_nothing_to_hook():
    enc = encoder("instance")
    fused = FusedEncoder(enc)
    assert list(fused.children()) == []  # its maps are overwritten in place: no sub-module to hook
    assert not any(p.data_ptr() == b.data_ptr() for p in enc.parameters() for b in fused.buffers())
    x = images(1)
    with torch.no_grad():
        before = fused(x)
        enc.conv1.weight.add_(1.0)  # the original changes; the copy does not follow
        assert torch.equal(fused(x), before)
    assert "norms=instance" in repr(fused)


def test_copies_and_pickles():
    fused = FusedEncoder(encoder("instance"))
    x = images(1)
    buf = io.BytesIO()
    torch.save(fused, buf)
    buf.seek(0)
    with torch.no_grad():
        want = fused(x)
        for other in (copy.deepcopy(fused), torch.load(buf, weights_only=False)):
            assert torch.equal(other(x), want)


def test_errors():
    fused = FusedEncoder(encoder("instance"))
    with pytest.raises(ValueError, match=r"x must be a \(B, 3, H, W\) image tensor, got \(1, 4, 8, 8\)"):
        fused(torch.rand(1, 4, 8, 8))
    with pytest.raises(ValueError, match="x must be float32 on the CPU"):
        fused(torch.rand(1, 3, 8, 8, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="FusedEncoder is inference-only"):
        fused(torch.rand(1, 3, 8, 8, requires_grad=True))


def test_not_supported_without_onednn(monkeypatch):
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    assert not FusedEncoder.supports(encoder("instance"))
