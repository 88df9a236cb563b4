"""The float32 CPU inference path runs the encoders channels-last (RAFTMSF._channels_last)."""

from unittest import mock

import torch

from raft_msf.model import raft_msf as raft_msf_module
from tests.model._builders import intrinsics, smooth_pair, tiny_model


def test_only_float32_cpu_inference_takes_it():
    model = tiny_model().eval()
    img = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        assert model._channels_last(img)
    assert not model._channels_last(img)  # autograd on: training layout
    with torch.no_grad():
        assert not model.train()._channels_last(img)
        assert not tiny_model(mixed_precision=True).eval()._channels_last(img)


def test_same_estimate_as_the_contiguous_encoders():
    model = tiny_model().eval()
    img1, img2 = smooth_pair(2, 32, 64)
    K = intrinsics(2, 32, 64)
    seen = []
    run = raft_msf_module._run_channels_last

    def spy(encoder, x):
        out = run(encoder, x)
        seen.append(out.is_contiguous())
        return out

    with torch.no_grad(), mock.patch.object(raft_msf_module, "_run_channels_last", spy):
        got = model(img1, img2, K)
    assert seen == [True, True]  # fnet and cnet ran channels-last, their outputs came back contiguous
    with torch.no_grad(), mock.patch.object(raft_msf_module.RAFTMSF, "_channels_last", lambda self, like: False):
        want = model(img1, img2, K)
    for a, b in zip(got.flow + got.disp + got.sf, want.flow + want.disp + want.sf):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
