"""Channels-last layouts of the inference snapshot (raft_msf.model.frozen): its image-by-image
encoders and the update block's channels-last heads give the contiguous results."""

import torch

from raft_msf.model import frozen as frozen_module
from tests.model._builders import smooth_pair, tiny_model


def test_encoders_image_by_image_give_the_batched_result():
    model = tiny_model().eval()
    with torch.no_grad():
        for m in model.cnet.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    img1, img2 = smooth_pair(2, 32, 64)
    pair = torch.cat([img1, img2])
    with torch.no_grad():
        for encoder in (model.fnet, model.cnet):  # instance norm; batch norm with running statistics
            got = frozen_module._run_channels_last(encoder, pair)
            assert got.is_contiguous(memory_format=torch.channels_last) and got.shape[0] == 4
            torch.testing.assert_close(got, encoder(pair), rtol=1e-5, atol=1e-5)


def _update_inputs(model, batch=2, h=4, w=8):
    cfg = model.config
    g = torch.Generator().manual_seed(1)
    corr_channels = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
    shapes = [(cfg.hidden_dim,), (corr_channels,), (2,), (1,), (3,)]
    net, corr, flow, disp, sf = (torch.randn(batch, *c, h, w, generator=g) for c in shapes)
    context = model.update_block.prepare(torch.randn(batch, cfg.context_dim, h, w, generator=g))
    return net, context, corr, flow, disp, sf


def test_heads_channels_last_give_the_contiguous_outputs():
    model = tiny_model().eval()
    args = _update_inputs(model)
    with torch.no_grad():
        want = model.update_block(*args, need_mask=True, heads_channels_last=False)
        got = model.update_block(*args, need_mask=True, heads_channels_last=True)
    for out in got[1:]:  # mask, disparity and scene-flow updates (the disparity's single channel is both)
        assert out.is_contiguous(memory_format=torch.channels_last)
    assert not got[1].is_contiguous() and not got[3].is_contiguous()
    assert got[0].is_contiguous() and all(out.is_contiguous() for out in want)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
