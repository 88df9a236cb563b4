"""The explicit inference snapshot (raft_msf.model.optimize / InferenceModel).

It must compute what the plain model computes (within float tolerance: folded batch norms,
packed oneDNN convolutions and channels-last layouts reassociate sums), take the fast
formulation it documents, never follow later changes of the original (a snapshot), and refuse
what it cannot snapshot.
"""

import copy
import dataclasses
import io
import warnings
from unittest import mock

import pytest
import torch
from torch import nn
from torch.nn.utils import parametrize, prune

from raft_msf.inference import predict
from raft_msf.model import InferenceModel, RAFTMSF, load_config, optimize
from raft_msf.model import frozen as frozen_module
from raft_msf.model import raft_msf as raft_msf_module
from raft_msf.model.fused_encoder import FusedEncoder
from raft_msf.model.packed import PackedConv2d, packing_available
from tests.model._builders import TINY, intrinsics, smooth_pair, tiny_model
from tests.model._onednn import all_reorders, run_verbose, weight_reorders

H, W = 32, 64
#: float32 snapshot vs plain model: measured max |difference| over these tests 2.3e-5 px of
#: flow and 5e-7 of disparity (AMD EPYC, AVX2, 2026-12-23); 10x margin for other oneDNN kernels.
FLOAT32 = dict(rtol=0.0, atol=2e-4)
#: bf16 snapshot vs the float32 plain model, tiny model, 3 iterations, seeds 0-3: disparity
#: 0.9-1.4e-3, scene flow 0.8-2.6e-3 m, flow 0.024-0.075 px (same host); about 2-3x margin.
BF16_DISP, BF16_SF, BF16_FLOW = 3e-3, 5e-3, 0.2


def _pair(batch=1):
    img1, img2 = smooth_pair(batch, H, W)
    return img1, img2, intrinsics(batch, H, W)


def _outputs(out):
    return out.disp + out.sf + out.flow


def _plain(model, *args, **kw):
    with torch.no_grad():
        return model(*args, **kw)


def _close(got, want, **tol):
    assert len(got) == len(want)
    for a, b in zip(_outputs(got), _outputs(want)):
        assert a.dtype == torch.float32 and not a.requires_grad
        torch.testing.assert_close(a, b, **tol)


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("final_only", [False, True])
def test_snapshot_equals_the_plain_model(batch, final_only):
    model = tiny_model().eval()
    pair = _pair(batch)
    fast = optimize(model)
    assert fast.precision == "float32"
    _close(fast(*pair, final_only=final_only), _plain(model, *pair, final_only=final_only), **FLOAT32)


def test_snapshot_equals_the_plain_model_bidirectional():
    model = tiny_model().eval()
    img1, img2, K = _pair(2)
    fast = optimize(model)
    with torch.no_grad():
        want = model.forward_bidirectional(img1, img2, K, K * 1.01)
    got = fast.forward_bidirectional(img1, img2, K, K * 1.01)
    for g, w in zip(got, want):
        _close(g, w, **FLOAT32)


@pytest.mark.parametrize("preset", ["small", "raft_msf"])
def test_snapshot_equals_the_plain_model_for_the_presets(preset):
    torch.manual_seed(0)
    model = RAFTMSF.from_config(load_config(preset)).eval()
    img1, img2 = smooth_pair(1, 64, 128)  # 4 pyramid levels need 1/8 maps of at least 8 x 8
    pair = (img1, img2, intrinsics(1, 64, 128))
    _close(optimize(model)(*pair, iters=2), _plain(model, *pair, iters=2), **FLOAT32)


@pytest.mark.parametrize("seed", [0, 1])
def test_bf16_snapshot_is_close_to_float32(seed):
    """Forced bf16 (on a CPU without native bf16 units the same oneDNN bf16 convolutions run, slower)."""
    model = tiny_model(seed=seed).eval()
    pair = _pair(1)
    fast = optimize(model, dtype=torch.bfloat16)
    assert fast.precision == "bfloat16"
    got, want = fast(*pair), _plain(model, *pair)
    for seq, tol in ((zip(got.disp, want.disp), BF16_DISP), (zip(got.sf, want.sf), BF16_SF),
                     (zip(got.flow, want.flow), BF16_FLOW)):
        for a, b in seq:
            assert a.dtype == torch.float32 and a.is_contiguous()
            err = float((a - b).abs().max())
            assert 0.0 < err <= tol  # bf16 ran (it is not the float32 result), and within its measured error


def test_bf16_snapshot_final_only_and_its_prepared_context():
    """final_only gives the last estimate of the full run; the GRU's constants are made once, in bf16."""
    model = tiny_model().eval()
    pair = _pair(1)
    fast = optimize(model, dtype=torch.bfloat16)
    seen = []
    real = fast.update_block.module.forward

    def spy(net, context, *rest):
        seen.append(context)
        return real(net, context, *rest)

    with mock.patch.object(fast.update_block.module, "forward", spy):
        full = fast(*pair)
    last = fast(*pair, final_only=True)
    for a, b in zip(_outputs(last), (full.disp[-1], full.sf[-1], full.flow[-1])):
        assert torch.equal(a, b)
    def leaves(value):
        return [t for v in value for t in leaves(v)] if isinstance(value, tuple) else [value]

    assert len(seen) == model.config.iters
    assert all(a is b for c in seen for a, b in zip(leaves(c), leaves(seen[0])))
    assert leaves(seen[0]) and all(t.dtype == torch.bfloat16 for t in leaves(seen[0]))


def test_default_precision_follows_the_config_and_the_cpu(monkeypatch):
    assert optimize(tiny_model().eval()).precision == "float32"
    mixed = tiny_model(mixed_precision=True).eval()
    monkeypatch.setattr(frozen_module, "cpu_has_native_bf16", lambda: True)
    assert optimize(mixed).precision == "bfloat16"
    monkeypatch.setattr(frozen_module, "cpu_has_native_bf16", lambda: False)
    with pytest.warns(UserWarning, match="runs emulated"):
        snap = optimize(mixed)
    assert snap.precision == "autocast"  # the model's own bf16 autocast, as the plain model runs
    pair = _pair(1)
    _close(snap(*pair, iters=2), _plain(mixed, *pair, iters=2), rtol=0.0, atol=1e-5)
    assert optimize(mixed, dtype=torch.float32).precision == "float32"


def test_bf16_without_native_units_warns_that_it_runs_emulated(monkeypatch):
    """A bf16 snapshot on a CPU without AMX-BF16 / AVX512-BF16 works but is slow: optimize says so."""
    mixed = tiny_model(mixed_precision=True).eval()
    monkeypatch.setattr(frozen_module, "cpu_has_native_bf16", lambda: False)
    with pytest.warns(UserWarning, match="no native bf16 matrix units"):
        assert optimize(mixed).precision == "autocast"
    with pytest.warns(UserWarning, match="pass dtype=torch.float32"):
        assert optimize(tiny_model().eval(), dtype=torch.bfloat16).precision == "bfloat16"
    monkeypatch.setattr(frozen_module, "cpu_has_native_bf16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # native units, or float32: nothing to say
        assert optimize(mixed).precision == "bfloat16"
        assert optimize(mixed, dtype=torch.float32).precision == "float32"
        monkeypatch.setattr(frozen_module, "cpu_has_native_bf16", lambda: False)
        assert optimize(tiny_model().eval()).precision == "float32"


@pytest.mark.skipif(not packing_available(), reason="this torch build has no oneDNN packing ops")
def test_the_snapshot_takes_the_fast_formulation():
    model = tiny_model().eval()
    with torch.no_grad():
        for m in model.cnet.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    fast = optimize(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.cnet.modules())  # folded
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.cnet.modules())  # the original kept
    assert type(fast.fnet) is FusedEncoder and type(fast.cnet) is FusedEncoder  # norms, ReLUs and adds fused
    assert "norms=instance" in repr(fast.fnet) and "norms=none" in repr(fast.cnet)
    assert not any(isinstance(m, (nn.ReLU, nn.LeakyReLU)) for m in fast.update_block.modules())  # all post-ops
    assert fast.update_block.encoder.conv.pad_outputs == 6  # room for the raw states
    for name in ("fnet", "cnet", "disp_init_head", "update_block"):  # the 1/8-resolution stages packed
        assert any(isinstance(m, PackedConv2d) for m in getattr(fast, name).modules()) == (
            name in ("disp_init_head", "update_block")), name
    assert not any(isinstance(m, PackedConv2d) for m in model.modules())

    batches, layouts = [], []
    for name in ("fnet", "cnet"):
        getattr(fast, name).register_forward_pre_hook(
            lambda m, args, name=name: batches.append((name, args[0].shape[0],
                                                       args[0].is_contiguous(memory_format=torch.channels_last))))
    upsample = raft_msf_module.convex_upsample

    def spy(x, mask, *rest):
        layouts.append(mask.is_contiguous(memory_format=torch.channels_last) and not mask.is_contiguous())
        return upsample(x, mask, *rest)

    img1, img2, K = _pair(2)
    with mock.patch.object(raft_msf_module, "convex_upsample", spy):
        got = fast(img1, img2, K)
        _plain(model, img1, img2, K)
    iters = model.config.iters
    # fnet on [img1, img2] (4 images) and cnet on img1, image by image and channels-last
    assert batches == [("fnet", 1, True)] * 4 + [("cnet", 1, True)] * 2
    assert layouts == [True] * iters + [False] * iters  # the heads' channels-last mask; the plain model's contiguous
    _close(got, _plain(model, img1, img2, K), **FLOAT32)


def test_a_snapshot_does_not_follow_the_original_and_a_new_one_does():
    model = tiny_model().eval()
    pair = _pair(1)
    fast = optimize(model)
    before = fast(*pair)
    with torch.no_grad():
        model.update_block.disp_head[-1].bias.add_(0.5)
        model.cnet.norm1.running_mean.add_(1.0)
    _close(fast(*pair), before, rtol=0.0, atol=0.0)
    changed = _plain(model, *pair)
    assert (changed.disp[-1] - before.disp[-1]).abs().max() > 1e-3
    _close(optimize(model)(*pair), changed, **FLOAT32)


@pytest.mark.parametrize("onednn", [True, False])  # off: the folded encoders run as nn.Conv2d modules
def test_pruning_weight_norm_and_parametrizations_are_baked_in(onednn, monkeypatch):
    if not onednn:
        monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    model = tiny_model().eval()
    prune.l1_unstructured(model.update_block.disp_head[0], "weight", amount=0.5)
    # a pruned convolution whose batch norm the snapshot folds into it: a pruning hook left in the
    # snapshot would recompute the weight from weight_orig * mask and lose the folded scale
    prune.l1_unstructured(model.cnet.conv1, "weight", amount=0.3)
    with torch.no_grad():
        model.cnet.norm1.running_mean.uniform_(-0.2, 0.2)
        model.cnet.norm1.running_var.uniform_(0.5, 2.0)
    nn.utils.weight_norm(model.update_block.sf_head[2])

    class Scale(nn.Module):
        def forward(self, w):
            return 0.5 * w

    parametrize.register_parametrization(model.disp_init_head.layers[0], "weight", Scale())
    with torch.no_grad():
        model.update_block.sf_head[2].weight_g.mul_(1.5)  # seen at the next forward only
    pair = _pair(1)
    fast = optimize(model)
    want = _plain(model, *pair)
    _close(fast(*pair), want, **FLOAT32)
    assert not any(len(m._forward_pre_hooks) for m in fast.modules())
    assert hasattr(model.update_block.disp_head[0], "weight_orig")  # the original is untouched
    assert parametrize.is_parametrized(model.disp_init_head.layers[0], "weight")
    _close(_plain(model, *pair), want, rtol=0.0, atol=0.0)


def test_the_snapshot_is_frozen():
    fast = optimize(tiny_model().eval())
    assert isinstance(fast, InferenceModel) and isinstance(fast, RAFTMSF)
    assert not fast.training and not any(p.requires_grad for p in fast.parameters())
    with pytest.raises(RuntimeError, match="no training mode"):
        fast.train()
    with pytest.raises(RuntimeError, match="frozen on cpu in float32"):
        fast.double()
    assert fast.to("cpu") is fast and fast.eval() is fast and fast.float() is fast
    img1, img2, K = _pair(1)
    img1.requires_grad_(True)
    out = fast(img1, img2, K)  # no autograd, even when it is enabled
    assert not any(t.requires_grad for t in _outputs(out))


def test_the_snapshot_copies_and_pickles():
    fast = optimize(tiny_model().eval())
    pair = _pair(1)
    want = fast(*pair)
    buf = io.BytesIO()
    torch.save(fast, buf)
    buf.seek(0)
    for other in (copy.deepcopy(fast), torch.load(buf, weights_only=False)):
        _close(other(*pair), want, rtol=0.0, atol=0.0)


def test_what_cannot_be_snapshot_is_refused():
    with pytest.raises(ValueError, match="eval mode"):
        optimize(tiny_model())
    partly = tiny_model().eval()
    partly.cnet.layer1.train()
    with pytest.raises(ValueError, match="cnet.layer1"):
        optimize(partly)
    hooked = tiny_model().eval()
    hooked.update_block.sf_head.register_forward_hook(lambda m, args, out: out)
    with pytest.raises(ValueError, match="model.update_block.sf_head has forward hooks"):
        optimize(hooked)
    with pytest.raises(ValueError, match="float32 model"):
        optimize(tiny_model().double().eval())
    with pytest.raises(ValueError, match="dtype must be"):
        optimize(tiny_model().eval(), dtype=torch.float16)
    fast = optimize(tiny_model().eval())
    with pytest.raises(TypeError, match="already an InferenceModel"):
        optimize(fast)
    with pytest.raises(TypeError, match="RAFTMSF"):
        optimize(nn.Conv2d(3, 3, 1))
    for bad in [(64,), (60, 64), (64.0, 64), (True, 64), 64, "ab"]:
        with pytest.raises(ValueError, match=r"image_size must be \(height, width\), positive multiples of 8"):
            optimize(tiny_model().eval(), image_size=bad)
    for bad in [0, 2.0, True, None]:
        with pytest.raises(ValueError, match="batch_size must be a positive int"):
            optimize(tiny_model().eval(), image_size=(64, 64), batch_size=bad)


def test_predict_runs_a_snapshot_of_a_plain_model():
    model = tiny_model().eval()
    img1, img2, K = _pair(1)
    calls = []
    real = frozen_module.optimize

    def spy(m, *args, **kw):
        calls.append((m, kw.get("image_size"), kw.get("batch_size")))
        return real(m, *args, **kw)

    with mock.patch.object(frozen_module, "optimize", spy):
        got = predict(model, img1[0], img2[0], K[0], size=None)
        again = predict(real(model), img1[0], img2[0], K[0], size=None)  # a snapshot passed: none made
        predict(model, img1[0], img2[0], K[0], size=(48, 96), flip_postprocess=True)
    # packed for the network input: its size, and the flipped pair in the same batch
    assert calls == [(model, (H, W), 1), (model, (48, 96), 2)]
    for name in ("disparity", "scene_flow_m", "optical_flow_px"):
        assert (getattr(got, name) == getattr(again, name)).all()
    model.train()
    predict(model, img1[0], img2[0], K[0], size=None)
    assert model.training  # its mode restored
    assert TINY["iters"] == model.config.iters


def test_a_sized_snapshot_computes_the_same_bits_at_any_size():
    model = tiny_model().eval()
    sized, default = optimize(model, image_size=(H, W), batch_size=2), optimize(model)
    assert sized.image_size == (H, W) and sized.batch_size == 2 and "image_size=(32, 64)" in repr(sized)
    assert default.image_size is None and default.batch_size is None
    bf16 = optimize(model, dtype=torch.bfloat16, image_size=(H, W), batch_size=2)
    assert bf16.image_size is None and bf16.batch_size is None  # nothing packed for it
    sizes = {m.input_size for m in sized.modules() if isinstance(m, PackedConv2d)}
    assert sizes and {(s[0], s[2], s[3]) for s in sizes} == {(2, H // 8, W // 8)}  # the (B, h, w) grid
    assert {m.input_size for m in default.modules() if isinstance(m, PackedConv2d)} == {None}
    if packing_available():  # the encoders' weights packed for one image of the size, or not at all
        assert sized.fnet.image_size == sized.cnet.image_size == (H, W) and sized.fnet._packed
        assert default.fnet.image_size is None and not default.fnet._packed
    for batch, size in [(2, (H, W)), (1, (48, 96))]:
        img1, img2 = smooth_pair(batch, *size)
        pair = (img1, img2, intrinsics(batch, *size))
        _close(sized(*pair), default(*pair), rtol=0.0, atol=0.0)


@pytest.mark.skipif(not packing_available(), reason="this torch build has no oneDNN packing ops")
def test_a_sized_snapshot_reorders_no_packed_weight(capfd):
    # the release's widths at a 64x64 image (an 8x8 grid): unsized, the motion encoder's 256 -> 192
    # convolution's weight was reordered on every call (72 ms of reorders per call; AMD EPYC Zen 5)
    torch.manual_seed(0)
    model = RAFTMSF(**{**dataclasses.asdict(load_config("release")), "iters": 2}).eval()
    img1, img2 = smooth_pair(1, 64, 64)
    pair = (img1, img2, intrinsics(1, 64, 64))
    for fast in (optimize(model, image_size=(64, 64)), optimize(model)):
        fast(*pair, final_only=True)  # oneDNN's primitives are made on the first call
        _, log = run_verbose(capfd, lambda: fast(*pair, final_only=True))
        reordered = weight_reorders(log)
        if fast.image_size is not None:  # every weight made once, for this size: no reorder at all
            assert all_reorders(log) == [], "the snapshot reorders a weight on every call at its own size"
        # the GRU packs its weights for each image's context, sized or not (1x5 and 5x1 convolutions)
        assert not [line for line in reordered if "x1x5," in line or "x5x1," in line]
