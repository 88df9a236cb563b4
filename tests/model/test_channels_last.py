"""The float32 CPU inference path runs the encoders and the update block's heads channels-last (RAFTMSF._channels_last)."""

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


def test_encoders_run_image_by_image_with_the_batched_result():
    model = tiny_model().eval()
    img1, img2 = smooth_pair(2, 32, 64)
    batches = {"fnet": [], "cnet": []}
    hooks = [getattr(model, name).register_forward_pre_hook(lambda m, args, name=name: batches[name].append(args[0].shape[0]))
             for name in batches]
    with torch.no_grad():
        model(img1, img2, intrinsics(2, 32, 64))
    for hook in hooks:
        hook.remove()
    assert batches == {"fnet": [1, 1, 1, 1], "cnet": [1, 1]}  # fnet on [img1, img2] (4 images), cnet on img1
    pair = torch.cat([img1, img2])
    with torch.no_grad():
        for encoder in (model.fnet, model.cnet):  # instance norm; batch norm with running statistics
            got = raft_msf_module._run_channels_last(encoder, pair)
            assert got.is_contiguous() and got.shape[0] == 4
            torch.testing.assert_close(got, encoder(pair.contiguous(memory_format=torch.channels_last)),
                                       rtol=1e-5, atol=1e-5)


def test_inference_runs_a_folded_context_encoder_rebuilt_when_the_weights_change():
    model = tiny_model().eval()
    img1, img2 = smooth_pair(1, 32, 64)
    K = intrinsics(1, 32, 64)
    with torch.no_grad():
        for m in model.cnet.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)

    def run():
        with torch.no_grad():
            got = model(img1, img2, K).flow[-1]
            with mock.patch.object(raft_msf_module.RAFTMSF, "_channels_last", lambda self, like: False):
                want = model(img1, img2, K).flow[-1]  # contiguous, unfolded
        return got, want

    got, want = run()
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3)
    folded = model._inference_copies["cnet"].get()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.cnet.modules())  # the original kept
    with torch.no_grad():
        model.cnet.norm1.running_mean.add_(3.0)  # a changed statistic must reach the folded copy
    got2, want2 = run()
    torch.testing.assert_close(got2, want2, rtol=1e-3, atol=1e-3)
    assert not torch.allclose(got2, got)


def test_a_context_encoder_left_in_training_mode_runs_unfolded():
    model = tiny_model().eval()
    model.cnet.train()  # batch statistics: nothing to fold, and no error
    img1, img2 = smooth_pair(1, 32, 64)
    with torch.no_grad():
        out = model(img1, img2, intrinsics(1, 32, 64))
    assert torch.isfinite(out.flow[-1]).all()
    assert model._inference_copies["cnet"].get() is model.cnet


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


def test_inference_upsamples_with_a_channels_last_mask():
    model = tiny_model().eval()
    img1, img2 = smooth_pair(1, 32, 64)
    K = intrinsics(1, 32, 64)
    layouts = []
    upsample = raft_msf_module.convex_upsample

    def spy(x, mask, *rest):
        layouts.append(mask.is_contiguous(memory_format=torch.channels_last) and not mask.is_contiguous())
        return upsample(x, mask, *rest)

    with torch.no_grad(), mock.patch.object(raft_msf_module, "convex_upsample", spy):
        model(img1, img2, K)
        with mock.patch.object(raft_msf_module.RAFTMSF, "_channels_last", lambda self, like: False):
            model(img1, img2, K)
    iters = model.config.iters
    assert layouts == [True] * iters + [False] * iters
