"""FusedEncoder (raft_msf.model.fused_encoder): an encoder's inference formulation against the encoder itself."""

import copy
import io

import pytest
import torch
from torch import nn

from raft_msf.model.encoder import BasicEncoder, InstanceNorm2d, fold_batch_norms
from raft_msf.model.fused_encoder import FusedEncoder
from raft_msf.model.packed import packing_available
from tests.model._onednn import all_reorders, run_verbose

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


def _copies(fused):
    """A deep copy of ``fused`` and one through torch.save / torch.load."""
    buf = io.BytesIO()
    torch.save(fused, buf)
    buf.seek(0)
    return copy.deepcopy(fused), torch.load(buf, weights_only=False)


def test_copies_and_pickles():
    fused = FusedEncoder(encoder("instance"))
    x = images(1)
    with torch.no_grad():
        want = fused(x)
        for other in _copies(fused):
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


@pytest.mark.parametrize("norm", ["instance", "batch"])
def test_an_image_size_packs_every_weight_with_the_bits_of_the_dense_ones(capfd, norm):
    # the release's widths: at 64x64, oneDNN's default blocking of two of fnet's weights is not
    # the one its convolutions pick (AMD EPYC Zen 5), which the small test encoders' always was
    torch.manual_seed(0)
    folded = fold_batch_norms(BasicEncoder(output_dim=256, norm=norm).eval())
    dense, sized = FusedEncoder(folded), FusedEncoder(folded, image_size=(64, 64))
    assert sized.image_size == (64, 64) and "image_size=(64, 64)" in repr(sized) and dense.image_size is None
    x = images(1, 64, 64).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want = dense(x)
        sized(x)  # oneDNN's primitives are made on the first call
    got, log = run_verbose(capfd, lambda: sized(x))
    assert all_reorders(log) == [], "a weight packed for its input is reordered on every call"
    assert torch.equal(got, want)
    with torch.no_grad():  # another size, or a batch: the same bits too
        other = images(2, 32, 24)
        assert torch.equal(sized(other), dense(other))


def test_an_image_size_survives_copies_pickles_and_load_state_dict():
    fused = FusedEncoder(encoder("instance"), image_size=[24, 40])
    x = images(1)
    with torch.no_grad():
        want = fused(x)
        for other in _copies(fused):
            assert other.image_size == (24, 40) and other._packed.keys() == fused._packed.keys()
            assert torch.equal(other(x), want)
        changed = FusedEncoder(encoder("instance", seed=1), image_size=(24, 40))
        fused.load_state_dict(changed.state_dict())  # the packed copies follow the loaded weights
        assert torch.equal(fused(x), changed(x))
    old_state = fused.__getstate__()
    del old_state["image_size"]  # a copy pickled before packing existed
    old = FusedEncoder.__new__(FusedEncoder)
    old.__setstate__(old_state)
    with torch.no_grad():
        assert old.image_size is None and old._packed == {} and torch.equal(old(x), changed(x))


def test_image_size_errors():
    for bad in [(24,), (24, 0), (24.0, 40), (True, 40), 24, "ab"]:
        with pytest.raises(ValueError, match=r"image_size must be \(H, W\) with positive ints"):
            FusedEncoder(encoder("instance"), image_size=bad)
