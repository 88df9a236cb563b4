"""The bf16 channels-last inference path (raft_msf.model.bf16) against the float32 model."""

import pytest
import torch

from raft_msf.model import RAFTMSF
from raft_msf.model import raft_msf as raft_msf_module
from raft_msf.model.bf16 import Bf16Runner, cpu_has_native_bf16
from raft_msf.model.encoder import BasicEncoder


@pytest.fixture
def bf16_path(monkeypatch):
    """Take the bf16 path on any CPU (without bf16 matrix units the same bf16 convolutions run, only slower)."""
    monkeypatch.setattr(raft_msf_module, "cpu_has_native_bf16", lambda: True)

SMALL = dict(feature_dim=32, hidden_dim=16, context_dim=16, encoder_dims=(8, 12, 16), corr_levels=2, corr_radius=2,
             motion_corr_dims=(16, 12), motion_state_dims=(8, 8), motion_dim=16, head_dims=(8, 8), mask_dim=16,
             disp_init_dim=8, iters=3)


def _pair(h=32, w=64):
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)
    K = torch.tensor([[[50.0, 0, (w - 1) / 2], [0, 50.0, (h - 1) / 2], [0, 0, 1]]])
    return img1, img2, K


def _models():
    torch.manual_seed(0)
    fp32 = RAFTMSF(**SMALL).eval()
    bf16 = RAFTMSF(**SMALL, mixed_precision=True).eval()
    bf16.load_state_dict(fp32.state_dict())
    return fp32, bf16


def test_close_to_float32(bf16_path):
    fp32, bf16 = _models()
    img1, img2, K = _pair()
    with torch.inference_mode():
        want, got = fp32(img1, img2, K), bf16(img1, img2, K)
    assert "_bf16_runners" in bf16.__dict__  # the path ran
    for a, b in zip(got.disp + got.sf, want.disp + want.sf):
        assert a.dtype == torch.float32 and a.is_contiguous()
        # bf16 keeps 8 mantissa bits: errors of a few 1e-2 relative after 3 updates
        torch.testing.assert_close(a, b, rtol=0.1, atol=0.05 * float(b.abs().max()))


def test_final_only_on_the_bf16_path(bf16_path):
    """final_only skips the bf16 mask head of the other iterations; the final estimate is the same."""
    _, bf16 = _models()
    img1, img2, K = _pair()
    with torch.inference_mode():
        full, last = bf16(img1, img2, K), bf16(img1, img2, K, final_only=True)
    assert len(last) == 1
    for a, b in zip(last.disp + last.sf + last.flow, (full.disp[-1], full.sf[-1], full.flow[-1])):
        assert torch.equal(a, b)


def test_prepared_context_stays_bf16_on_the_bf16_path(bf16_path, monkeypatch):
    """The GRU's per-image constants are made once in bf16 and reach every update as they are."""
    _, bf16 = _models()
    img1, img2, K = _pair()
    seen = []
    real_call = Bf16Runner.call

    def spy(self, method, *args, **kw):
        if method == "forward" and isinstance(self.module, type(bf16.update_block)):
            seen.append(args[1])
        return real_call(self, method, *args, **kw)

    monkeypatch.setattr(Bf16Runner, "call", spy)
    with torch.inference_mode():
        bf16(img1, img2, K)
    assert len(seen) == bf16.iters and all(c is seen[0] for c in seen)
    assert all(t.dtype == torch.bfloat16 for p in seen[0] for t in p)


def test_copy_follows_weight_changes_and_state_dict_unchanged(bf16_path):
    fp32, bf16 = _models()
    keys = list(bf16.state_dict())
    img1, img2, K = _pair()
    with torch.no_grad():
        first = bf16(img1, img2, K).disp[-1]
        for p in bf16.update_block.parameters():
            p.mul_(0.5)
        second = bf16(img1, img2, K).disp[-1]
    assert not torch.equal(first, second)
    assert list(bf16.state_dict()) == keys
    assert sum(p.numel() for p in bf16.parameters()) == sum(p.numel() for p in fp32.parameters())


def test_not_used_when_training_or_with_autograd():
    _, bf16 = _models()
    img1, _, _ = _pair()
    assert not bf16._native_bf16(img1)  # autograd on
    with torch.no_grad():
        assert bf16._native_bf16(img1) == cpu_has_native_bf16()
        bf16.train()
        assert not bf16._native_bf16(img1)


def test_runner_matches_module_in_float_tolerance_of_bf16():
    torch.manual_seed(0)
    enc = BasicEncoder(16, "batch", (8, 12, 16)).eval()
    x = torch.rand(2, 3, 32, 48)
    runner = Bf16Runner(enc)
    with torch.no_grad():
        got, want = runner(x), enc(x)
    assert got.dtype == torch.float32 and got.is_contiguous()
    # bf16 keeps 8 mantissa bits: ~1e-2 relative through the encoder's 14 convs
    torch.testing.assert_close(got, want, rtol=0.05, atol=0.02 * float(want.abs().max()))
