"""bf16 stages (raft_msf.model.bf16.Bf16Stage) and the model's bf16 autocast against float32.

The bf16 snapshot of the whole model is tested in test_frozen.py.
"""

import torch

from raft_msf.model.bf16 import Bf16Stage
from raft_msf.model.encoder import BasicEncoder
from tests.model._builders import intrinsics, smooth_pair, tiny_model

#: bf16 keeps 8 mantissa bits: through the encoder's 14 convolutions the max error measured
#: 0.6-1.2 % of the output's max |value| (seeds 0-3, AMD EPYC AVX2, 2026-12-23); 2x margin.
ENCODER_REL = 0.025
#: The tiny model under bf16 autocast, 2 iterations, seeds 0-3: max |disparity error| 0.7-1.4e-3,
#: scene flow 1.4-2.8e-3 m (same host); about 2-4x margin.
AUTOCAST_DISP, AUTOCAST_SF = 3e-3, 6e-3


def test_stage_matches_the_module_within_bf16_error():
    torch.manual_seed(0)
    enc = BasicEncoder(16, "batch", (8, 12, 16)).eval()
    x = torch.rand(2, 3, 32, 48)
    stage = Bf16Stage(enc)
    assert all(p.dtype == torch.bfloat16 for p in stage.parameters())
    assert all(p.dtype == torch.float32 for p in enc.parameters())  # the original untouched
    with torch.no_grad():
        got, want = stage(x), enc(x)
    assert got.dtype == torch.float32 and got.is_contiguous()
    err = float((got - want).abs().max())
    assert 0.0 < err <= ENCODER_REL * float(want.abs().max())


def test_stage_is_a_copy_that_does_not_follow_the_original():
    torch.manual_seed(0)
    enc = BasicEncoder(16, "batch", (8, 12, 16)).eval()
    stage = Bf16Stage(enc)
    x = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        before = stage(x)
        enc.conv2.bias.add_(1.0)
        assert torch.equal(stage(x), before)


def test_float_outputs_false_keeps_bf16_channels_last():
    torch.manual_seed(0)
    enc = BasicEncoder(16, "batch", (8, 12, 16)).eval()
    with torch.no_grad():
        out = Bf16Stage(enc).call("forward", torch.rand(1, 3, 32, 48), float_outputs=False)
    assert out.dtype == torch.bfloat16 and out.is_contiguous(memory_format=torch.channels_last)


def test_autocast_mixed_precision_is_bf16_and_close_to_float32():
    img1, img2 = smooth_pair(1, 32, 64)
    K = intrinsics(1, 32, 64)
    mixed, ref = tiny_model(mixed_precision=True), tiny_model()
    out, want = mixed(img1, img2, K, iters=2), ref(img1, img2, K, iters=2)
    for t in out.disp + out.sf + out.flow:
        assert t.dtype == torch.float32 and torch.isfinite(t).all()
    disp_err = float((out.disp[-1] - want.disp[-1]).abs().max())
    sf_err = float((out.sf[-1] - want.sf[-1]).abs().max())
    assert 0.0 < disp_err <= AUTOCAST_DISP and 0.0 < sf_err <= AUTOCAST_SF  # bf16 ran, within its error
